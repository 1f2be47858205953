"""raycast_depth against MuJoCo's C ray caster (``mujoco.mj_ray``) and closed-form checks."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from goflock_jax import raycast_depth as rd
from goflock_jax.types import World

from helpers import make_world, rays_f64

SMALL = rd.Camera(width=32, height=24)  # keeps the mj_ray loops short
render = jax.jit(rd.render_depth, static_argnums=1)


def world_to_mjcf(world: World, spheres=(), sphere_radius=0.15) -> str:
    geoms = []
    w = jax.tree_util.tree_map(np.asarray, world)
    for c, s, yaw, m in zip(w.box_center, w.box_size, w.box_yaw, w.box_mask, strict=True):
        if m:
            geoms.append(
                f'<geom type="box" pos="{c[0]} {c[1]} {c[2]}" size="{s[0] / 2} {s[1] / 2} '
                f'{s[2] / 2}" euler="0 0 {yaw}"/>'
            )
    for c, r, z, m in zip(w.cyl_center, w.cyl_radius, w.cyl_z, w.cyl_mask, strict=True):
        if m:
            geoms.append(
                f'<geom type="cylinder" pos="{c[0]} {c[1]} {(z[0] + z[1]) / 2}" '
                f'size="{r} {(z[1] - z[0]) / 2}"/>'
            )
    for c, r, m in zip(w.ell_center, w.ell_radii, w.ell_mask, strict=True):
        if m:
            geoms.append(
                f'<geom type="ellipsoid" pos="{c[0]} {c[1]} {c[2]}" size="{r[0]} {r[1]} {r[2]}"/>'
            )
    for p in spheres:
        geoms.append(f'<geom type="sphere" pos="{p[0]} {p[1]} {p[2]}" size="{sphere_radius}"/>')
    body = "\n".join(geoms)
    return f'<mujoco><compiler angle="radian"/><worldbody>{body}</worldbody></mujoco>'


def mj_depth(xml, camera, position, rotation):
    """Z-depth image from mj_ray, one call per pixel; +inf outside [near, far]."""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    rays = rays_f64(camera)
    rot = np.asarray(rotation, np.float64)
    pnt = np.asarray(position, np.float64)
    gid = np.zeros(1, np.int32)
    out = np.full((camera.height, camera.width), np.inf)
    for r in range(camera.height):
        for c in range(camera.width):
            vec = rot @ rays[r, c]
            dist = mujoco.mj_ray(model, data, pnt, vec, None, 1, -1, gid)
            if dist >= 0:
                z = dist * rays[r, c, 0]
                if camera.near <= z <= camera.far:
                    out[r, c] = z
    return out


def assert_depth_equal(got, want, tol=1e-4):
    got = np.asarray(got)
    assert not np.isnan(got).any()
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    both = np.isfinite(got)
    np.testing.assert_allclose(got[both], want[both], atol=tol, rtol=0)


MIXED = make_world(
    boxes=[
        ((4.0, 1.0, 1.0), (1.0, 2.0, 2.0), 0.3),
        ((6.0, -2.0, 1.5), (0.5, 3.0, 3.0), -0.7),
        ((3.0, -0.5, -0.5), (1.0, 1.0, 0.4), 1.2),
        ((2.0, 0.0, 0.0), (0.5, 0.5, 0.5), 0.0, False),  # masked: must not appear
    ],
    cyls=[
        (5.0, 0.0, 0.4, -1.0, 3.0),
        (8.0, 2.5, 0.8, 0.0, 1.0),
        (1.5, 0.0, 0.3, 0.0, 2.0, False),  # masked
    ],
    ells=[
        ((3.5, 1.5, 2.0), (0.6, 0.3, 0.9)),
        ((7.0, -0.5, 0.5), (1.0, 1.5, 0.5)),
    ],
)


def random_rotation(seed):
    return Rotation.random(random_state=seed).as_matrix().astype(np.float32)


def look_at(pos, target, roll=0.0):
    """Camera-to-world rotation looking from ``pos`` at ``target``, rolled about the axis."""
    f = np.asarray(target, float) - pos
    f /= np.linalg.norm(f)
    left = np.cross([0.0, 0.0, 1.0], f)
    left /= np.linalg.norm(left)
    rot = np.stack([f, left, np.cross(f, left)], axis=1)
    return (rot @ Rotation.from_euler("x", roll).as_matrix()).astype(np.float32)


POSES = [
    ("axis", np.array([0.0, 0.0, 1.0]), np.eye(3)),
    ("yaw-pitch", np.array([-1.0, 0.5, 1.2]), np.asarray(rd.yaw_pitch_rotation(0.2, 0.15))),
    ("tilted", np.array([0.5, -0.3, 1.0]), Rotation.from_euler("zyx", [0.1, 0.2, 0.3]).as_matrix()),
    (
        "look-back-rolled",
        np.array([10.0, 3.0, 2.5]),
        look_at(np.array([10.0, 3, 2.5]), (5, 0, 1), 0.7),
    ),
]


@pytest.mark.parametrize("name,pos,rot", POSES, ids=[p[0] for p in POSES])
def test_matches_mj_ray_mixed_scene(name, pos, rot):
    rot = np.asarray(rot, np.float32)
    cam = dataclasses.replace(SMALL, max_primitives=None)
    got = render(MIXED, cam, pos, rot)
    want = mj_depth(world_to_mjcf(MIXED), cam, pos, rot)
    assert np.isfinite(want).sum() > 50  # the scene is actually in view
    assert_depth_equal(got, want)


def test_camera_inside_and_near_things():
    world = make_world(
        boxes=[((0.0, 0.0, 1.0), (1.0, 1.0, 1.0), 0.4)],  # camera inside this one
        cyls=[(0.8, 0.35, 0.3, 0.0, 2.0)],  # surface 0.1 m from the camera
        ells=[((-0.2, 0.9, 1.0), (0.5, 0.5, 0.5))],
    )
    xml = world_to_mjcf(world)
    for seed, pos in enumerate([(0.0, 0.0, 1.0), (0.4, 0.35, 1.0), (-0.2, 0.9, 1.2)]):
        rot = random_rotation(seed)
        for near in (0.0, 0.2):
            cam = dataclasses.replace(SMALL, near=near, max_primitives=None)
            got = render(world, cam, np.array(pos), rot)
            want = mj_depth(xml, cam, pos, rot)
            assert_depth_equal(got, want)
    # Inside the box with near = 0: every pixel sees the box's inside.
    cam = dataclasses.replace(SMALL, near=0.0)
    assert np.isfinite(np.asarray(render(world, cam, np.array([0.0, 0, 1]), rot))).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_matches_mj_ray_random_scenes(seed):
    rng = np.random.default_rng(seed)
    boxes = [
        (rng.uniform([1, -4, 0], [9, 4, 2]), rng.uniform(0.2, 2.0, 3), rng.uniform(-3, 3))
        for _ in range(6)
    ]
    cyls = []
    for _ in range(6):
        x, y = rng.uniform([1, -4], [9, 4])
        z0 = rng.uniform(-1, 1)
        cyls.append((x, y, rng.uniform(0.1, 0.8), z0, z0 + rng.uniform(0.3, 3)))
    ells = [(rng.uniform([1, -4, 0], [9, 4, 2]), rng.uniform(0.2, 1.2, 3)) for _ in range(6)]
    world = make_world(boxes, cyls, ells)
    pos = np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.3, 3)
    rot = np.asarray(rd.yaw_pitch_rotation(rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3)))
    cam = dataclasses.replace(SMALL, max_primitives=None)
    got = render(world, cam, pos, rot)
    want = mj_depth(world_to_mjcf(world), cam, pos, rot)
    assert np.isfinite(want).sum() > 100
    assert_depth_equal(got, want)


LEVEL_RENDER = jax.jit(rd.render_depth, static_argnums=1, static_argnames="level")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_level_camera_path_matches_mj_ray(seed):
    """The column/row-separable path of a level camera against mj_ray: random boxes with yaw,
    cylinders, ellipsoids and drone spheres, yaw from every quadrant, camera inside nothing."""
    rng = np.random.default_rng(10 + seed)
    yaw = rng.uniform(-np.pi, np.pi)
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    left = np.array([-fwd[1], fwd[0], 0.0])

    def ahead(lo, hi, side):
        return fwd * rng.uniform(lo, hi) + left * rng.uniform(-side, side)

    boxes = [(ahead(2, 9, 3) + [0, 0, rng.uniform(0, 2)], rng.uniform(0.2, 2.0, 3),
              rng.uniform(-3, 3)) for _ in range(4)]  # fmt: skip
    cyls = [(*ahead(2, 9, 3)[:2], rng.uniform(0.1, 0.8), z0, z0 + rng.uniform(0.5, 3))
            for z0 in rng.uniform(-1, 1.5, 4)]  # fmt: skip
    ells = [(ahead(2, 9, 3) + [0, 0, rng.uniform(0, 2)], rng.uniform(0.2, 1.2, 3))
            for _ in range(4)]  # fmt: skip
    world = make_world(boxes, cyls, ells)
    others = np.stack([ahead(1, 4, 1) + [0, 0, 1.0] for _ in range(2)]).astype(np.float32)
    pos = np.array([0.0, 0.0, 1.0], np.float32)
    rot = np.asarray(rd.yaw_pitch_rotation(yaw))
    cam = dataclasses.replace(SMALL, max_primitives=None)
    got = LEVEL_RENDER(world, cam, pos, rot, others, 0.2, level=True)
    want = mj_depth(world_to_mjcf(world, others, 0.2), cam, pos, rot)
    assert np.isfinite(want).sum() > 100
    assert_depth_equal(got, want)
    generic = LEVEL_RENDER(world, cam, pos, rot, others, 0.2, level=False)
    assert_depth_equal(got, np.asarray(generic), tol=1e-4)


def test_drone_spheres_visible_and_masked():
    others = np.array([[2.0, 0.0, 1.0], [3.0, 0.6, 1.2], [1.0, -0.3, 0.9]], np.float32)
    pos, rot = np.array([0.0, 0.0, 1.0]), np.eye(3, dtype=np.float32)
    cam = dataclasses.replace(SMALL, max_primitives=None)
    vis = render(MIXED, cam, pos, rot, others=others, other_radius=0.25)
    want = mj_depth(world_to_mjcf(MIXED, others, 0.25), cam, pos, rot)
    assert_depth_equal(vis, want)
    plain = np.asarray(render(MIXED, cam, pos, rot))
    vis = np.asarray(vis)
    drone_px = vis < plain - 1e-3  # pixels where a drone is in front of the obstacles
    assert drone_px.sum() > 10
    masked = np.asarray(rd.mask_drones(vis, cam, pos, rot, others, 0.25))
    assert np.isinf(masked[drone_px]).all()
    np.testing.assert_array_equal(
        masked[~drone_px & np.isfinite(vis)], vis[~drone_px & np.isfinite(vis)]
    )
    # A drone switched off by others_mask is not drawn.
    off = render(MIXED, cam, pos, rot, others, 0.25, np.array([False, False, False]))
    np.testing.assert_array_equal(np.asarray(off), plain)


def test_camera_rays_geometry():
    cam = rd.Camera()
    rays = np.asarray(rd.camera_rays(cam))
    assert rays.shape == (48, 64, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(rays, rays_f64(cam), atol=1e-6)
    # Centre of an even-sized image: the four central rays are symmetric about +x.
    centre = rays[23:25, 31:33].reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(centre / np.linalg.norm(centre), [1, 0, 0], atol=1e-6)
    assert (rays[0, :, 2] > 0).all() and (rays[-1, :, 2] < 0).all()  # row 0 is the top
    assert (rays[:, 0, 1] > 0).all() and (rays[:, -1, 1] < 0).all()  # column 0 is the left (+y)
    # Corner rays span the field of view (pixel centres, so slightly inside it).
    half_h = math.degrees(math.atan2(rays[24, 0, 1], rays[24, 0, 0]))
    assert 87 / 2 - 1.5 < half_h < 87 / 2


def test_flat_wall_depth_is_constant():
    """A wall perpendicular to the optical axis has the same z-depth in every pixel."""
    wall = make_world(boxes=[((5.5, 0, 1), (1.0, 40.0, 40.0), 0.0)])
    depth = np.asarray(render(wall, rd.Camera(), np.array([0.0, 0, 1]), np.eye(3)))
    np.testing.assert_allclose(depth, 5.0, atol=2e-5)


def test_culling_equals_full_when_far_primitives_out_of_range():
    rng = np.random.default_rng(7)
    near = [
        ((rng.uniform(2, 8), rng.uniform(-3, 3), rng.uniform(0, 2)), (0.5, 0.5, 1.0), 0.3)
        for _ in range(10)
    ]
    # 60 primitives out of range (beyond far along any pixel ray) and 30 behind the camera.
    far = [
        ((rng.uniform(20, 40), rng.uniform(-20, 20), 1.0), (1.0, 1.0, 2.0), 0.0) for _ in range(60)
    ]
    behind = [
        ((rng.uniform(-6, -1), rng.uniform(-3, 3), 1.0), (0.5, 0.5, 2.0), 0.0) for _ in range(30)
    ]
    cyls = [(rng.uniform(2, 8), rng.uniform(-3, 3), 0.3, 0.0, 2.0) for _ in range(5)]
    world = make_world(near + far + behind, cyls, [((5.0, 0.0, 3.0), (0.5, 0.5, 0.5))])
    pos, rot = np.array([0.0, 0.0, 1.0]), np.eye(3, dtype=np.float32)
    full = render(world, dataclasses.replace(SMALL, max_primitives=None), pos, rot)
    culled = render(world, dataclasses.replace(SMALL, max_primitives=16), pos, rot)
    assert np.isfinite(np.asarray(full)).sum() > 100
    np.testing.assert_array_equal(np.asarray(culled), np.asarray(full))
    # With too few slots the image is allowed to change, but only by losing far surfaces.
    tiny = np.asarray(render(world, dataclasses.replace(SMALL, max_primitives=3), pos, rot))
    full = np.asarray(full)
    assert (tiny >= full).all()


def test_world_smaller_than_max_primitives_and_empty():
    world = make_world(boxes=[((3, 0, 1), (1, 1, 1), 0.0)], pad=0)
    d = render(world, dataclasses.replace(SMALL, max_primitives=32), np.zeros(3), np.eye(3))
    assert np.isfinite(np.asarray(d)).any()
    empty = make_world(pad=0)
    d = render(empty, SMALL, np.zeros(3), np.eye(3))
    assert np.isinf(np.asarray(d)).all()


def test_noise_statistics_on_flat_wall():
    cam = rd.Camera(depth_noise_std0=0.01, depth_noise_quadratic=0.004, dropout_prob=0.1)
    wall = make_world(boxes=[((4.5, 0, 1), (1.0, 40.0, 40.0), 0.0)])  # z = 4 m everywhere
    keys = jax.random.split(jax.random.PRNGKey(0), 20)
    f = jax.jit(
        jax.vmap(lambda k: rd.render_depth_noisy(wall, cam, jnp.array([0.0, 0, 1]), jnp.eye(3), k))
    )
    depth = np.asarray(f(keys))
    assert not np.isnan(depth).any()
    valid = np.isfinite(depth)
    n = depth.size
    drop = 1 - valid.mean()
    assert abs(drop - 0.1) < 4 * math.sqrt(0.1 * 0.9 / n)
    std = 0.01 + 0.004 * 16.0
    vals = depth[valid]
    assert abs(vals.mean() - 4.0) < 4 * std / math.sqrt(vals.size)
    assert abs(vals.std() / std - 1) < 0.03


def test_noise_keeps_inf_and_range():
    cam = rd.Camera(width=16, height=12, depth_noise_std0=0.5, depth_noise_quadratic=0.1)
    depth = jnp.full((12, 16), jnp.inf).at[:6].set(9.9).at[6:9].set(0.25)
    out = np.asarray(rd.apply_depth_noise(depth, cam, jax.random.PRNGKey(1)))
    assert not np.isnan(out).any()
    assert np.isinf(out[9:]).all()
    fin = out[np.isfinite(out)]
    assert ((fin >= cam.near) & (fin <= cam.far)).all()


def test_jit_vmap_matches_loop_and_no_recompile():
    cam = SMALL
    pos = jnp.array([[0.0, 0.0, 1.0], [0.5, -0.5, 1.2], [-1.0, 1.0, 0.8]])
    rots = jnp.stack([rd.yaw_pitch_rotation(y, 0.1) for y in (0.0, -0.3, 0.4)])
    traces = []

    def one(p, r):
        traces.append(1)
        return rd.render_depth(MIXED, cam, p, r)

    f = jax.jit(jax.vmap(one))
    batched = np.asarray(f(pos, rots))
    f(pos + 0.1, rots)
    assert len(traces) == 1
    for i in range(3):
        np.testing.assert_allclose(
            batched[i], np.asarray(render(MIXED, cam, pos[i], rots[i])), atol=1e-5
        )


def test_camera_validation():
    with pytest.raises(ValueError, match="fov_h"):
        rd.Camera(fov_h=0.0)
    with pytest.raises(ValueError, match="near"):
        rd.Camera(near=5.0, far=1.0)
    with pytest.raises(ValueError, match="dropout"):
        rd.Camera(dropout_prob=1.5)
    hash(rd.Camera())


def test_scan_and_vector_intersection_agree():
    prims = rd._generic_primitives(MIXED)
    dirs = rd.world_rays(SMALL, jnp.asarray(POSES[2][2], jnp.float32)).reshape(-1, 3)
    origin = jnp.asarray(POSES[2][1], jnp.float32)
    t_scan = np.asarray(rd._intersect(prims, origin, dirs, mode="scan"))
    t_vec = np.asarray(rd._intersect(prims, origin, dirs, mode="vector"))
    assert np.isfinite(t_scan).sum() > 100
    np.testing.assert_array_equal(np.isinf(t_scan), np.isinf(t_vec))
    fin = np.isfinite(t_scan)
    np.testing.assert_allclose(t_scan[fin], t_vec[fin], atol=1e-5, rtol=0)
