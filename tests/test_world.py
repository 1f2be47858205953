"""Tests of goflock_jax.world against independent NumPy/SciPy references.

References (test-only): dense surface sampling of each primitive (nearest sample = brute-force
nearest point, sign from the primitive's implicit inequality), SciPy refinement of the nearest
ellipsoid point, a SciPy ``brentq`` solution of the Lagrange condition for ellipsoids, closed
forms for spheres and simple cylinder/box configurations.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import optimize
from scipy.spatial import Delaunay, cKDTree

from goflock_jax import geometry, scenarios
from goflock_jax import world as world_lib
from goflock_jax.types import replace

# ------------------------------------------------------------------------------------------
# NumPy references
# ------------------------------------------------------------------------------------------


def _rot(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box_surface(c, size, yaw, h=0.02):
    """Dense samples of a box surface (grid of spacing <= h on every face)."""
    half = np.asarray(size) / 2
    faces = []
    for ax in range(3):
        o1, o2 = [a for a in range(3) if a != ax]
        u = np.linspace(-half[o1], half[o1], int(np.ceil(2 * half[o1] / h)) + 1)
        v = np.linspace(-half[o2], half[o2], int(np.ceil(2 * half[o2] / h)) + 1)
        uu, vv = np.meshgrid(u, v, indexing="ij")
        for sg in (-1, 1):
            f = np.zeros((uu.size, 3))
            f[:, ax] = sg * half[ax]
            f[:, o1], f[:, o2] = uu.ravel(), vv.ravel()
            faces.append(f)
    return np.concatenate(faces) @ _rot(yaw).T + np.asarray(c)


def box_inside(p, c, size, yaw):
    q = (np.asarray(p) - c) @ _rot(yaw)
    return np.all(np.abs(q) < np.asarray(size) / 2, -1)


def cyl_surface(c, r, z, h=0.02):
    n_ang = int(np.ceil(2 * np.pi * r / h))
    t = np.linspace(0, 2 * np.pi, n_ang, endpoint=False)
    zz = np.linspace(z[0], z[1], int(np.ceil((z[1] - z[0]) / h)) + 1)
    tt, zg = np.meshgrid(t, zz, indexing="ij")
    side = np.stack([c[0] + r * np.cos(tt.ravel()), c[1] + r * np.sin(tt.ravel()), zg.ravel()], -1)
    g = np.arange(-r, r + h, h)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    keep = gx**2 + gy**2 <= r * r
    disc = np.stack([c[0] + gx[keep], c[1] + gy[keep]], -1)
    caps = [np.concatenate([disc, np.full((len(disc), 1), zc)], -1) for zc in z]
    return np.concatenate([side, *caps])


def cyl_inside(p, c, r, z):
    p = np.asarray(p)
    rho = np.hypot(p[..., 0] - c[0], p[..., 1] - c[1])
    return (rho < r) & (p[..., 2] > z[0]) & (p[..., 2] < z[1])


def ell_surface(c, e, n=400):
    th = np.linspace(0, np.pi, n)
    ph = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
    tt, pp = np.meshgrid(th, ph, indexing="ij")
    u = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1).reshape(-1, 3)
    return np.asarray(c) + u * np.asarray(e)


def ell_inside(p, c, e):
    return np.sum(((np.asarray(p) - c) / e) ** 2, -1) < 1


def nearest_sample(points, surf):
    """(index of the nearest surface sample, its distance) for each point (k-d tree)."""
    dist, idx = cKDTree(surf).query(np.asarray(points, np.float64))
    return idx, dist


def ell_refined_nearest(p, c, e, tree):
    """Nearest ellipsoid point: best dense sample, then a SciPy refinement on the surface
    parametrised radially, x(v) = c + e * v / |v|."""
    p, c, e = (np.asarray(a, np.float64) for a in (p, c, e))
    _, k = tree.query(p)
    v0 = (tree.data[k] - c) / e

    def x_of(v):
        return c + e * v / np.linalg.norm(v)

    res = optimize.minimize(
        lambda v: np.sum((x_of(v) - p) ** 2), v0, method="Nelder-Mead",
        options=dict(xatol=1e-10, fatol=1e-14, maxiter=4000),
    )  # fmt: skip
    x = x_of(res.x)
    d = np.linalg.norm(x - p)
    return x, (-d if ell_inside(p, c, e) else d)


def ell_sd_brentq(p, c, e):
    """Signed distance via the Lagrange condition sum (e_i y_i / (t + e_i^2))^2 = 1 solved by
    SciPy's brentq (generic points: no coordinate on the smallest axis exactly 0)."""
    y = np.abs(np.asarray(p, np.float64) - c)
    e = np.asarray(e, np.float64)
    emin = e.min()

    def f(t):
        return np.sum((e * y / (t + e * e)) ** 2) - 1.0

    lo = -emin * emin + 1e-15 * emin * emin
    hi = np.linalg.norm(e * y) + 1.0
    if f(lo) <= 0:  # degenerate (cannot happen for the generic points used here)
        raise AssertionError("degenerate point in ell_sd_brentq")
    t = optimize.brentq(f, lo, hi, xtol=1e-14, rtol=1e-14, maxiter=500)
    x = e * e * y / (t + e * e)
    d = np.linalg.norm(x - y)
    return -d if ell_inside(p, c, e) else d


def ref_box_sd(p, c, size, yaw):
    """Closed-form box SDF written per case (outside: distance to the clamped point)."""
    q = (np.asarray(p, np.float64) - c) @ _rot(yaw)
    half = np.asarray(size) / 2
    if np.all(np.abs(q) <= half):
        return -np.min(half - np.abs(q))
    return np.linalg.norm(q - np.clip(q, -half, half))


def ref_cyl_sd(p, c, r, z):
    p = np.asarray(p, np.float64)
    rho = math.hypot(p[0] - c[0], p[1] - c[1])
    if rho <= r and z[0] <= p[2] <= z[1]:
        return -min(r - rho, p[2] - z[0], z[1] - p[2])
    dr = max(rho - r, 0.0)
    dz = max(z[0] - p[2], p[2] - z[1], 0.0)
    return math.hypot(dr, dz)


def ref_box_sd_many(p, c, size, yaw):
    """Vectorised ``ref_box_sd``."""
    q = (np.asarray(p, np.float64) - c) @ _rot(yaw)
    half = np.asarray(size) / 2
    inside = np.all(np.abs(q) <= half, -1)
    return np.where(
        inside, -np.min(half - np.abs(q), -1), np.linalg.norm(q - np.clip(q, -half, half), axis=-1)
    )


def ref_cyl_sd_many(p, c, r, z):
    """Vectorised ``ref_cyl_sd``."""
    p = np.asarray(p, np.float64)
    rho = np.hypot(p[:, 0] - c[0], p[:, 1] - c[1])
    inside = (rho <= r) & (p[:, 2] >= z[0]) & (p[:, 2] <= z[1])
    depth = np.minimum.reduce([r - rho, p[:, 2] - z[0], z[1] - p[:, 2]])
    dz = np.maximum.reduce([z[0] - p[:, 2], p[:, 2] - z[1], np.zeros(len(p))])
    return np.where(inside, -depth, np.hypot(np.maximum(rho - r, 0.0), dz))


def ref_sphere_sd(p, c, r):
    return np.linalg.norm(np.asarray(p, np.float64) - c) - r


# ------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------

BOUNDS = [[-20.0, -20.0, -20.0], [20.0, 20.0, 20.0]]
RASTERIZE = jax.jit(geometry.rasterize, static_argnums=3)


def one_world(boxes=(), cylinders=(), ellipsoids=(), capacity=None):
    return world_lib.make_world(
        boxes=boxes, cylinders=cylinders, ellipsoids=ellipsoids, bounds=BOUNDS,
        starts=[[-19.0, -19.0, -19.0]], goal=[19.0, 19.0, 19.0], capacity=capacity,
    )  # fmt: skip


def batched_sd(world, pts):
    f = jax.jit(jax.vmap(lambda p: geometry.signed_distance(world, p)))
    return np.asarray(f(jnp.asarray(pts, jnp.float32)), np.float64)


def batched_nearest(world, pts):
    f = jax.jit(jax.vmap(lambda p: geometry.nearest_obstacle_point(world, p)))
    x, d = f(jnp.asarray(pts, jnp.float32))
    return np.asarray(x, np.float64), np.asarray(d, np.float64)


def points_around(rng, c, extent, n):
    return np.asarray(c) + rng.uniform(-1, 1, (n, 3)) * np.asarray(extent)


BOX = dict(center=[1.0, -0.5, 0.8], size=[2.0, 1.2, 1.6], yaw=0.6)
CYL = dict(center=[0.5, 1.0], radius=0.8, z=[-0.5, 1.5])
ELL = dict(center=[-0.5, 0.3, 1.0], radii=[1.6, 0.9, 0.6])


# ------------------------------------------------------------------------------------------
# Signed distance and nearest point per primitive
# ------------------------------------------------------------------------------------------


def test_box_signed_distance_and_nearest_vs_sampling():
    rng = np.random.default_rng(0)
    w = one_world(boxes=[BOX])
    c, s, yaw = np.array(BOX["center"]), np.array(BOX["size"]), BOX["yaw"]
    pts = points_around(rng, c, [2.5, 2.5, 2.5], 150)
    surf = box_surface(c, s, yaw)
    k, dist = nearest_sample(pts, surf)
    ref = np.where(box_inside(pts, c, s, yaw), -dist, dist)
    sd = batched_sd(w, pts)
    np.testing.assert_allclose(sd, ref, atol=0.015)
    np.testing.assert_allclose(sd, [ref_box_sd(p, c, s, yaw) for p in pts], atol=2e-5)
    np.testing.assert_allclose(
        ref_box_sd_many(pts, c, s, yaw), [ref_box_sd(p, c, s, yaw) for p in pts]
    )
    x, d = batched_nearest(w, pts)
    np.testing.assert_allclose(d, sd, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(x - pts, axis=1), np.abs(sd), atol=2e-5)
    # on the surface: inside-or-on the box and on at least one face
    q = np.abs((x - c) @ _rot(yaw))
    assert np.all(q <= s / 2 + 1e-5)
    assert np.all(np.min(np.abs(q - s / 2), 1) < 1e-5)
    out = ref > 0.05
    np.testing.assert_allclose(x[out], surf[k[out]], atol=0.03)


def test_cylinder_signed_distance_caps_and_edges():
    rng = np.random.default_rng(1)
    w = one_world(cylinders=[CYL])
    c, r, z = np.array(CYL["center"]), CYL["radius"], np.array(CYL["z"])
    pts = [points_around(rng, [c[0], c[1], 0.5], [1.8, 1.8, 1.8], 120)]
    # near the caps, the rims and the axis
    ang = rng.uniform(0, 2 * np.pi, 40)
    for rad, zz in [(r + 0.1, z[1] + 0.1), (r - 0.05, z[1] + 0.02), (r + 0.02, z[0] - 0.03),
                    (0.3, z[1] - 0.05), (r - 0.01, 0.5), (0.0, z[0] + 0.2)]:  # fmt: skip
        pts.append(
            np.stack([c[0] + rad * np.cos(ang), c[1] + rad * np.sin(ang), np.full(40, zz)], -1)
        )
    pts = np.concatenate(pts)
    surf = cyl_surface(c, r, z)
    k, dist = nearest_sample(pts, surf)
    ref = np.where(cyl_inside(pts, c, r, z), -dist, dist)
    sd = batched_sd(w, pts)
    np.testing.assert_allclose(sd, ref, atol=0.015)
    np.testing.assert_allclose(sd, [ref_cyl_sd(p, c, r, z) for p in pts], atol=2e-5)
    np.testing.assert_allclose(ref_cyl_sd_many(pts, c, r, z), [ref_cyl_sd(p, c, r, z) for p in pts])
    # closed forms: above the cap, beside the wall, diagonal from the rim
    closed_forms = [([c[0], c[1], 2.5], 1.0), ([c[0] + 2.0, c[1], 0.5], 2.0 - r),
                    ([c[0] + r + 0.3, c[1], z[1] + 0.4], 0.5), ([c[0], c[1], 0.5], -r)]  # fmt: skip
    got = batched_sd(w, np.array([p for p, _ in closed_forms]))
    np.testing.assert_allclose(got, [e for _, e in closed_forms], atol=1e-5)
    x, d = batched_nearest(w, pts)
    np.testing.assert_allclose(np.linalg.norm(x - pts, axis=1), np.abs(sd), atol=2e-5)
    rho = np.hypot(x[:, 0] - c[0], x[:, 1] - c[1])
    on_side = np.abs(rho - r) < 1e-5
    on_cap = (np.minimum(np.abs(x[:, 2] - z[0]), np.abs(x[:, 2] - z[1])) < 1e-5) & (rho <= r + 1e-5)
    assert np.all(on_side | on_cap)
    out = ref > 0.05
    np.testing.assert_allclose(x[out], surf[k[out]], atol=0.03)


def test_ellipsoid_signed_distance_vs_refined_sampling():
    rng = np.random.default_rng(2)
    w = one_world(ellipsoids=[ELL])
    c, e = np.array(ELL["center"]), np.array(ELL["radii"])
    pts = points_around(rng, c, 1.6 * e, 40)
    # degenerate and near-degenerate points: centre, axes, the plane of the smallest axis
    special = [[0, 0, 0], [0.3, 0, 0], [0, 0.2, 0], [0.5, 0.3, 0], [0.5, 0.3, 1e-4], [0, 0, 0.3],
               [2.0, 0, 0]]  # fmt: skip
    pts = np.concatenate([pts, c + np.array(special)])
    tree = cKDTree(ell_surface(c, e, 200))
    ref = np.array([ell_refined_nearest(p, c, e, tree) for p in pts], dtype=object)
    ref_x = np.stack(ref[:, 0]).astype(np.float64)
    ref_d = ref[:, 1].astype(np.float64)
    sd = batched_sd(w, pts)
    np.testing.assert_allclose(sd, ref_d, atol=2e-5)
    x, d = batched_nearest(w, pts)
    np.testing.assert_allclose(np.sum(((x - c) / e) ** 2, 1), 1.0, atol=2e-5)
    np.testing.assert_allclose(np.linalg.norm(x - pts, axis=1), np.abs(sd), atol=2e-5)
    generic = np.abs(ref_d) > 0.05
    generic[-7:-1] = False  # nearest point not unique at the centre / on the axes
    np.testing.assert_allclose(x[generic], ref_x[generic], atol=2e-3)
    # the brentq oracle used below agrees with the refined sampling
    for p, dref in zip(pts[:20], ref_d[:20], strict=True):
        assert abs(ell_sd_brentq(p, c, e) - dref) < 1e-6


def test_sphere_closed_form_and_extreme_ellipsoids():
    rng = np.random.default_rng(3)
    sph = dict(center=[0.5, -1.0, 2.0], radii=[1.3, 1.3, 1.3])
    flat = dict(center=[5.0, 5.0, 5.0], radii=[3.0, 2.0, 0.1])
    w = one_world(ellipsoids=[sph, flat])
    pts = points_around(rng, sph["center"], [2.5, 2.5, 2.5], 200)
    np.testing.assert_allclose(
        batched_sd(w, pts), [ref_sphere_sd(p, sph["center"], 1.3) for p in pts], atol=3e-6
    )
    c, e = np.array(flat["center"]), np.array(flat["radii"])
    pts = points_around(rng, c, [3.5, 2.5, 0.5], 100)
    ref = [ell_sd_brentq(p, c, e) for p in pts]
    np.testing.assert_allclose(batched_sd(w, pts), ref, atol=2e-5)


def test_union_min_and_padding_ignored():
    rng = np.random.default_rng(4)
    w = one_world(boxes=[BOX], cylinders=[CYL], ellipsoids=[ELL], capacity=(3, 4, 5))
    pts = points_around(rng, [0.5, 0.3, 0.8], [3, 3, 3], 200)
    ref = np.minimum.reduce([
        [ref_box_sd(p, BOX["center"], BOX["size"], BOX["yaw"]) for p in pts],
        [ref_cyl_sd(p, CYL["center"], CYL["radius"], CYL["z"]) for p in pts],
        [ell_sd_brentq(p, np.array(ELL["center"]), np.array(ELL["radii"])) for p in pts],
    ])  # fmt: skip
    np.testing.assert_allclose(batched_sd(w, pts), ref, atol=2e-5)
    np.testing.assert_allclose(geometry.np_signed_distance(w, pts), ref, atol=1e-6)


def test_empty_world_is_far():
    w = one_world()
    p = jnp.array([1.0, 2.0, 3.0])
    x, d = batched_nearest(w, p[None])
    assert d[0] == geometry.FAR and x[0, 0] > 1e5 and batched_sd(w, p[None])[0] == geometry.FAR
    w3, w4, dist = jax.jit(lambda a, b: geometry.segment_obstacle_closest(w, a, b, 8))(p, p + 1.0)
    assert float(dist) == geometry.FAR and np.all(np.isfinite(np.asarray(w3)))
    grid = RASTERIZE(w, jnp.zeros(3), 1.0, (3, 3, 3), 0.5)
    assert not np.asarray(grid).any()


def test_gradients_finite_at_degenerate_points_and_match_fd():
    w = one_world(
        boxes=[BOX], cylinders=[CYL], ellipsoids=[ELL, dict(center=[4.0, 4, 4], radii=[1.0, 1, 1])]
    )
    grad = jax.jit(jax.grad(lambda p: geometry.signed_distance(w, p)))
    bc, cc, ec = np.array(BOX["center"]), np.array(CYL["center"]), np.array(ELL["center"])
    half = np.array(BOX["size"]) / 2
    corner = bc + _rot(BOX["yaw"]) @ half
    special = [bc, corner, bc + _rot(BOX["yaw"]) @ np.array([half[0], 0, 0]), [cc[0], cc[1], 0.5],
               [cc[0], cc[1], CYL["z"][1]], [cc[0] + CYL["radius"], cc[1], CYL["z"][1]], ec,
               ec + [0, 0, ELL["radii"][2]], [4.0, 4, 4], ec + [0.4, 0.1, 0.0]]  # fmt: skip
    for p in special:
        g = np.asarray(grad(jnp.asarray(p, jnp.float32)))
        assert np.all(np.isfinite(g)), (p, g)
    # gradient is the outward unit normal at generic points (finite differences)
    rng = np.random.default_rng(5)
    f = jax.jit(lambda p: geometry.signed_distance(w, p))
    for p in points_around(rng, [0.5, 0.3, 0.8], [2.5, 2.5, 2.0], 25):
        g = np.asarray(grad(jnp.asarray(p, jnp.float32)))
        h = 1e-3
        fd = [(float(f(jnp.asarray(p + h * ei))) - float(f(jnp.asarray(p - h * ei)))) / (2 * h)
              for ei in np.eye(3)]  # fmt: skip
        if abs(float(f(jnp.asarray(p, jnp.float32)))) > 0.01:
            np.testing.assert_allclose(g, fd, atol=0.03)
            assert abs(np.linalg.norm(g) - 1) < 1e-4


def test_jit_with_constant_world_equals_traced_world():
    """Closing over a world makes it a compile-time constant; XLA's constant folding must not
    change the answer (it once turned a 1/1e-30 guard into inf * 0 at ellipsoid centres)."""
    w = one_world(
        boxes=[BOX], cylinders=[CYL], ellipsoids=[ELL, dict(center=[4.0, 4, 4], radii=[1.0, 1, 1])]
    )
    pts = jnp.asarray(
        [ELL["center"], [4.0, 4, 4], BOX["center"], [0.6, 1.0, 0.5], [3.0, 3.0, 3.0]], jnp.float32
    )
    closed = jax.jit(jax.vmap(lambda p: geometry.nearest_obstacle_point(w, p)))(pts)
    traced = jax.jit(jax.vmap(geometry.nearest_obstacle_point, (None, 0)))(w, pts)
    for i in range(len(pts)):
        np.testing.assert_allclose(closed[0][i], traced[0][i], atol=1e-6)
    g_closed = jax.jit(jax.vmap(jax.grad(lambda p: geometry.signed_distance(w, p))))(pts)
    g_traced = jax.jit(jax.vmap(jax.grad(geometry.signed_distance, 1), (None, 0)))(w, pts)
    np.testing.assert_allclose(g_closed, g_traced, atol=1e-6)
    assert np.all(np.linalg.norm(np.asarray(g_closed), axis=1) > 0.99)


def test_nearest_point_in_mixed_world_is_brute_force_nearest():
    rng = np.random.default_rng(6)
    w = one_world(boxes=[BOX], cylinders=[CYL], ellipsoids=[ELL])
    surf = np.concatenate([
        box_surface(BOX["center"], BOX["size"], BOX["yaw"], 0.03),
        cyl_surface(np.array(CYL["center"]), CYL["radius"], CYL["z"], 0.03),
        ell_surface(ELL["center"], ELL["radii"], 250),
    ])  # fmt: skip
    pts = points_around(rng, [0.5, 0.3, 0.8], [3.5, 3.5, 3.0], 150)
    sd = batched_sd(w, pts)
    pts = pts[sd > 0.05]
    k, dist = nearest_sample(pts, surf)
    x, d = batched_nearest(w, pts)
    np.testing.assert_allclose(d, dist, atol=0.02)
    np.testing.assert_allclose(np.linalg.norm(x - pts, axis=1), d, atol=2e-5)
    assert np.all(np.abs(geometry.np_signed_distance(w, x)) < 2e-5)
    np.testing.assert_allclose(x, surf[k], atol=0.05)


# ------------------------------------------------------------------------------------------
# Segment, rasterisation
# ------------------------------------------------------------------------------------------

SPHERE = dict(center=[-1.5, -1.5, 0.5], radii=[0.7, 0.7, 0.7])


def _seg_world_ref_sd(p):
    """Reference signed distance of the segment test's world at points [..., 3]."""
    p = np.atleast_2d(p)
    d = np.minimum.reduce([
        ref_box_sd_many(p, np.array(BOX["center"]), BOX["size"], BOX["yaw"]),
        ref_cyl_sd_many(p, CYL["center"], CYL["radius"], CYL["z"]),
        np.linalg.norm(p - np.array(SPHERE["center"]), axis=-1) - 0.7,
    ])  # fmt: skip
    return d if len(d) > 1 else float(d[0])


def test_segment_obstacle_closest_vs_brute_force():
    rng = np.random.default_rng(7)
    w = one_world(boxes=[BOX], cylinders=[CYL], ellipsoids=[SPHERE])
    f = jax.jit(jax.vmap(lambda a, b: geometry.segment_obstacle_closest(w, a, b, 32)))
    a = rng.uniform([-5, -5, -1], [5, 5, 3], (40, 3))
    b = rng.uniform([-5, -5, -1], [5, 5, 3], (40, 3))
    b[0] = a[0]  # degenerate segment
    w3, w4, dist = (
        np.asarray(v, np.float64)
        for v in f(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
    )
    ts = np.linspace(0, 1, 3001)
    checked = 0
    for i in range(len(a)):
        seg = a[i] + ts[:, None] * (b[i] - a[i])
        brute = _seg_world_ref_sd(seg)
        # w4 lies on the segment
        ab = b[i] - a[i]
        t = np.clip(np.dot(w4[i] - a[i], ab) / max(np.dot(ab, ab), 1e-12), 0, 1)
        assert np.linalg.norm(a[i] + t * ab - w4[i]) < 1e-4
        assert abs(dist[i] - _seg_world_ref_sd(w4[i])) < 1e-4
        if brute.min() > 0.02:  # the segment stays outside: w3 on a surface, |w3 - w4| = min
            checked += 1
            assert abs(_seg_world_ref_sd(w3[i])) < 1e-4
            assert abs(dist[i] - brute.min()) < 5e-3, (i, dist[i], brute.min())
            assert abs(np.linalg.norm(w3[i] - w4[i]) - brute.min()) < 5e-3
        else:
            assert dist[i] < 0.02 + 5e-3
    assert checked >= 15


def test_rasterize_vs_numpy_loop():
    w = one_world(boxes=[BOX], cylinders=[CYL], ellipsoids=[ELL], capacity=(2, 2, 2))
    origin, cell, shape, inflate = np.array([-3.0, -2.5, -1.0]), 0.5, (14, 11, 8), 0.4
    occ = np.asarray(RASTERIZE(w, jnp.asarray(origin, jnp.float32), cell, shape, inflate))
    assert occ.shape == shape and occ.dtype == bool
    ref = np.zeros(shape, bool)
    margin = np.zeros(shape)
    for i in range(shape[0]):
        for j in range(shape[1]):
            for k in range(shape[2]):
                p = origin + (np.array([i, j, k]) + 0.5) * cell
                d = min(
                    ref_box_sd(p, np.array(BOX["center"]), BOX["size"], BOX["yaw"]),
                    ref_cyl_sd(p, CYL["center"], CYL["radius"], CYL["z"]),
                    ell_sd_brentq(p, np.array(ELL["center"]), np.array(ELL["radii"])),
                )
                ref[i, j, k] = d < inflate
                margin[i, j, k] = abs(d - inflate)
    clear = margin > 1e-4
    np.testing.assert_array_equal(occ[clear], ref[clear])
    assert 0.05 < ref.mean() < 0.6
    np.testing.assert_array_equal(np.asarray(geometry.known_grid_origin(w)), BOUNDS[0])


# ------------------------------------------------------------------------------------------
# Construction, stacking, JSON, validation
# ------------------------------------------------------------------------------------------


def test_make_world_padding_and_capacity():
    w = one_world(boxes=[BOX], cylinders=[CYL], capacity=(3, 2, 4))
    assert w.capacity == (3, 2, 4)
    assert w.box_mask.tolist() == [True, False, False] and not np.asarray(w.ell_mask).any()
    assert np.all(np.asarray(w.box_center)[1:] == world_lib.PAD_CENTER)
    assert np.all(np.asarray(w.ell_radii) > 0) and w.box_center.dtype == jnp.float32
    assert one_world().capacity == (1, 1, 1)
    with pytest.raises(ValueError, match="capacity for boxes"):
        one_world(boxes=[BOX, BOX], capacity=(1, 1, 1))


def test_stack_worlds_pads_and_vmaps():
    ws = [
        one_world(boxes=[BOX]),
        one_world(cylinders=[CYL, dict(center=[3.0, 3.0], radius=0.5, z=[0.0, 1.0])]),
        one_world(
            boxes=[BOX], ellipsoids=[ELL, SPHERE, dict(center=[2.0, -2, 0], radii=[0.5, 1, 1.5])]
        ),
    ]
    batch = world_lib.stack_worlds(ws)
    assert batch.capacity == (1, 2, 3) and batch.starts.shape == (3, 1, 3)
    for name in world_lib._fields():
        assert getattr(batch, name).dtype == getattr(ws[0], name).dtype, name
    pts = jnp.asarray(np.random.default_rng(8).uniform(-3, 3, (3, 3)), jnp.float32)
    batched = jax.jit(jax.vmap(geometry.signed_distance))(batch, pts)
    f = jax.jit(geometry.signed_distance)  # one compile per capacity
    loop = [float(f(w, p)) for w, p in zip(ws, pts, strict=True)]
    np.testing.assert_allclose(batched, loop, atol=1e-6)
    back = world_lib.unstack_worlds(batch)
    assert len(back) == 3 and back[0].capacity == (1, 2, 3)
    np.testing.assert_array_equal(
        np.asarray(world_lib.world_at(batch, 2).ell_center), np.asarray(ws[2].ell_center)
    )
    two = world_lib.make_world(bounds=BOUNDS, starts=[[0.0, 0, 0], [1.0, 1, 1]], goal=[5.0, 5, 5])
    with pytest.raises(ValueError, match="same agent count"):
        world_lib.stack_worlds([ws[0], two])
    world_lib.validate_world(batch)


def _sample_dict():
    return {
        "bounds": [[0.0, -16.0, 0.0], [40.0, 16.0, 6.0]],
        "boxes": [{"center": [20.0, 0.1, 0.0], "size": [0.5, 5.0, 100.0], "yaw": 0.1},
                  {"center": [25.0, 3.0, 1.0], "size": [1.0, 1.0, 2.0], "yaw": 0.0}],
        "cylinders": [{"center": [30.0, -4.0], "radius": 0.7, "z": [-1.0, 3.3]}],
        "ellipsoids": [{"center": [15.0, 7.0, 3.0], "radii": [1.5, 2.0, 1.1]}],
        "starts": [[5.0, 0.0, 3.0], [5.0, 2.7, 3.0], [7.3, 1.0, 3.1]],
        "goal": [35.0, 1.0, 3.0],
    }  # fmt: skip


def test_json_round_trip_exact(tmp_path):
    path = tmp_path / "w.json"
    path.write_text(json.dumps(_sample_dict()))
    w = world_lib.load_world(path, capacity=(4, 3, 2))
    assert w.capacity == (4, 3, 2)
    world_lib.save_world(w, tmp_path / "w2.json")
    saved = json.loads((tmp_path / "w2.json").read_text())
    assert saved == _sample_dict()  # shortest float32 decimals: the original text values
    w2 = world_lib.load_world(tmp_path / "w2.json", capacity=(4, 3, 2))
    for k in world_lib._fields():
        np.testing.assert_array_equal(np.asarray(getattr(w, k)), np.asarray(getattr(w2, k)))
    # a random float32 world survives bit for bit
    rng = np.random.default_rng(9)
    d = _sample_dict()
    d["boxes"][0]["yaw"] = float(rng.normal())
    d["ellipsoids"][0]["radii"] = rng.uniform(0.5, 2, 3).tolist()
    w3 = world_lib.world_from_dict(d)
    world_lib.save_world(w3, tmp_path / "w3.json")
    w4 = world_lib.load_world(tmp_path / "w3.json")
    for k in world_lib._fields():
        np.testing.assert_array_equal(np.asarray(getattr(w3, k)), np.asarray(getattr(w4, k)))


@settings(max_examples=200, deadline=None)
@given(st.floats(width=32, allow_nan=False, allow_infinity=False))
def test_float32_text_round_trip(x):
    x32 = np.float32(x)
    assert np.float32(json.loads(json.dumps(world_lib._f32_to_py(x32)))) == x32


def _mutate(path_keys, value):
    def apply(d):
        node = d
        for k in path_keys[:-1]:
            node = node[k]
        if value is KeyError:
            del node[path_keys[-1]]
        else:
            node[path_keys[-1]] = value
        return d

    return apply


@pytest.mark.parametrize(
    "mutation, message",
    [
        (
            _mutate(["boxes", 1, "size"], [1.0, -1.0, 2.0]),
            r"boxes\[1\]\.size must be 3 positive numbers",
        ),
        (_mutate(["boxes", 0, "size"], [1.0, 2.0]), r"boxes\[0\]\.size must be 3 positive"),
        (_mutate(["boxes", 0, "center"], [1.0, "a", 2.0]), r"boxes\[0\]\.center must be 3 finite"),
        (_mutate(["boxes", 0, "yaw"], "north"), r"boxes\[0\]\.yaw must be a finite number"),
        (_mutate(["boxes", 0, "colour"], "red"), r"boxes\[0\] has unknown key"),
        (_mutate(["cylinders", 0, "radius"], 0.0), r"cylinders\[0\]\.radius must be a positive"),
        (_mutate(["cylinders", 0, "z"], [3.0, 1.0]), r"cylinders\[0\]\.z must be \[zmin, zmax\]"),
        (_mutate(["cylinders", 0, "center"], KeyError), r"cylinders\[0\] is missing \['center'\]"),
        (_mutate(["ellipsoids", 0, "radii"], [1.0, 1.0, float("nan")]), r"ellipsoids\[0\]\.radii"),
        (_mutate(["bounds"], [[0.0, 0.0, 0.0], [0.0, 1.0, 1.0]]), r"bounds must be"),
        (_mutate(["starts"], []), r"starts must be a non-empty list"),
        (_mutate(["starts", 2], [1.0, 2.0]), r"starts\[2\] must be 3 finite"),
        (_mutate(["goal"], KeyError), r"missing \['goal'\]"),
        (_mutate(["boxes"], {"center": [0, 0, 0]}), r"boxes must be a list"),
        (_mutate(["obstacles"], []), r"unknown key\(s\) \['obstacles'\]"),
        (_mutate(["goal"], [20.0, 0.5, 3.0]), r"goal .* boxes\[0\]"),  # inside the wall
        (_mutate(["starts", 1], [5.0, 0.1, 3.0]), r"starts\[0\] and starts\[1\]"),
        (_mutate(["starts", 0], [-1.0, 0.0, 3.0]), r"starts\[0\] .* outside bounds"),
    ],
)
def test_bad_world_files(tmp_path, mutation, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(mutation(_sample_dict())))
    with pytest.raises(ValueError, match=message):
        world_lib.load_world(path)


def test_bad_json_text(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        world_lib.load_world(path)


def test_validate_world_rejects():
    base = _sample_dict()
    world_lib.validate_world(world_lib.world_from_dict(base))
    # start overlapping the cylinder (within clearance of its side)
    d = _sample_dict()
    d["cylinders"][0]["center"] = [5.9, 0.0]
    with pytest.raises(ValueError, match=r"starts\[0\] .* cylinders\[0\]"):
        world_lib.validate_world(world_lib.world_from_dict(d))
    # goal near (not inside) the ellipsoid: within the clearance
    d = _sample_dict()
    d["goal"] = [15.0, 7.0, 3.0 + 1.1 + 0.2]
    with pytest.raises(ValueError, match=r"goal .* ellipsoids\[0\]"):
        world_lib.validate_world(world_lib.world_from_dict(d))
    world_lib.validate_world(world_lib.world_from_dict(d), clearance=0.1)
    # array-level problems that bypass the parser
    w = world_lib.world_from_dict(base)
    bad = [
        (dict(box_size=w.box_size.at[1, 0].set(-1.0)), r"boxes\[1\]\.size must be positive"),
        (dict(cyl_radius=w.cyl_radius.at[0].set(0.0)), r"cylinders\[0\]\.radius must be positive"),
        (
            dict(ell_radii=w.ell_radii.at[0, 2].set(-0.1)),
            r"ellipsoids\[0\]\.radii must be positive",
        ),
        (dict(ell_center=w.ell_center.at[0, 0].set(jnp.nan)), r"ell_center has non-finite"),
        (dict(goal=w.goal.at[2].set(jnp.inf)), r"goal has non-finite"),
        (dict(bounds=w.bounds.at[1, 2].set(-1.0)), r"bounds min .* must be < max"),
        (dict(cyl_z=w.cyl_z.at[0, 1].set(-5.0)), r"cylinders\[0\]\.z"),
        (dict(goal=w.goal.at[0].set(100.0)), r"goal .* outside bounds"),
    ]
    for change, message in bad:
        with pytest.raises(ValueError, match=message):
            world_lib.validate_world(replace(w, **change))


# ------------------------------------------------------------------------------------------
# Scenario generators
# ------------------------------------------------------------------------------------------


def _arrays(w):
    return {k: np.asarray(getattr(w, k)) for k in world_lib._fields()}


@pytest.mark.parametrize("name", list(scenarios.SCENARIOS))
def test_generators_deterministic_fixed_capacity_valid(name):
    gen = scenarios.SCENARIOS[name]
    a, b, c = gen(3), gen(3), gen(4)
    for k, v in _arrays(a).items():
        np.testing.assert_array_equal(v, _arrays(b)[k])
    assert not np.array_equal(np.asarray(a.starts), np.asarray(c.starts))
    caps = {gen(s).capacity for s in range(4)}
    assert caps == {scenarios.SCENARIO_CAPACITY[name]}
    world_lib.validate_world(c)
    # a JAX key works as a seed and is deterministic too
    k1, k2 = gen(jax.random.key(7)), gen(jax.random.PRNGKey(7))
    np.testing.assert_array_equal(np.asarray(k1.starts), np.asarray(gen(jax.random.key(7)).starts))
    world_lib.validate_world(k2)
    # bounds: the known-map grid covers them at 0.5 m; all but the forest fit 56 x 32 x 6 m
    ext = np.asarray(a.bounds[1] - a.bounds[0])
    shape = scenarios.SCENARIO_GRID[name]
    assert np.all(np.array(shape) * 0.5 >= ext - 1e-6) and np.all(np.array(shape) * 0.5 < ext + 0.5)
    if name != "forest":
        assert np.all(ext <= np.array([56.0, 32.0, 6.0]))
    # the agent count and the start spacing
    n = {"pillar": 6}.get(name, 9)
    assert a.n_agents == n
    s = np.asarray(a.starts)
    dist = np.linalg.norm(s[:, None] - s[None], axis=-1) + np.eye(n) * 1e9
    assert 2.0 < dist.min() < 3.5
    assert world_lib.stack_worlds([a, c]).starts.shape == (2, n, 3)
    assert gen(0, n_agents=4).n_agents == 4


def test_wall_and_pillar_block_the_direct_line():
    for gen, (sx, sy) in [
        (scenarios.wall, (0.5, 5.0)),
        (scenarios.pillar, (scenarios.PILLAR_SIDE, scenarios.PILLAR_SIDE)),
    ]:
        for seed in range(5):
            w = gen(seed)
            centroid, goal = np.asarray(w.starts).mean(0), np.asarray(w.goal)
            np.testing.assert_allclose(np.asarray(w.box_size[0]), [sx, sy, 100.0], rtol=1e-6)
            assert 8.0 < float(w.box_center[0, 0]) - centroid[0] < 12.0
            assert 8.0 < goal[0] - float(w.box_center[0, 0]) < 12.0
            line = centroid + np.linspace(0, 1, 400)[:, None] * (goal - centroid)
            assert geometry.np_signed_distance(w, line).min() < 0, (gen.__name__, seed)


def _outlines_2d(w, canopy=False):
    """Dense 2D outlines of the obstacles (tall boxes and cylinders; or canopy ellipses)."""
    t = np.linspace(0, 2 * np.pi, 240, endpoint=False)
    circle = np.stack([np.cos(t), np.sin(t)], -1)
    out = []
    if canopy:
        for i in np.flatnonzero(w.ell_mask):
            c, e = np.asarray(w.ell_center[i]), np.asarray(w.ell_radii[i])
            if c[2] >= scenarios.CANOPY_MIN_Z:
                out.append(c[:2] + e[:2] * circle)
        return out
    for i in np.flatnonzero(w.box_mask):
        c, s, yaw = np.asarray(w.box_center[i]), np.asarray(w.box_size[i]), float(w.box_yaw[i])
        u = np.linspace(-0.5, 0.5, 60)
        sides = [np.stack([u * s[0], np.full_like(u, g * s[1] / 2)], -1) for g in (-1, 1)]
        sides += [np.stack([np.full_like(u, g * s[0] / 2), u * s[1]], -1) for g in (-1, 1)]
        loc = np.concatenate(sides)
        out.append(loc @ _rot(yaw)[:2, :2].T + c[:2])
    for i in np.flatnonzero(w.cyl_mask):
        out.append(np.asarray(w.cyl_center[i]) + float(w.cyl_radius[i]) * circle)
    return out


def _pair_gap(a, b):
    return np.min(np.linalg.norm(a[:, None] - b[None], axis=-1))


def _nn_gaps(outl):
    cents = np.array([o.mean(0) for o in outl])
    gaps = []
    for i, o in enumerate(outl):
        d = np.linalg.norm(cents - cents[i], axis=1)
        d[i] = np.inf
        gaps.append(min(_pair_gap(o, outl[j]) for j in np.argsort(d)[:6]))
    return np.array(gaps)


def _delaunay_gaps(outl, max_gap=6.0):
    cents = np.array([o.mean(0) for o in outl])
    edges = {
        tuple(sorted((s[a], s[(a + 1) % 3]))) for s in Delaunay(cents).simplices for a in range(3)
    }
    g = np.array([_pair_gap(outl[i], outl[j]) for i, j in edges])
    return g[g < max_gap]


def test_pillars_gap_statistics():
    """Random layout: every nearest-neighbour gap (dense outlines, independent of the
    generator's bounding circles) >= the 2.5 m minimum; typical gap about 3 m."""
    gaps, counts = [], []
    for seed in range(4):
        w = scenarios.pillars(seed)
        nb, nc = int(w.box_mask.sum()), int(w.cyl_mask.sum())
        counts.append((nb, nc))
        assert 0.3 < nb / (nb + nc) < 0.7
        np.testing.assert_allclose(
            np.asarray(w.box_size)[np.asarray(w.box_mask), 0], math.sqrt(2), rtol=1e-6
        )
        np.testing.assert_allclose(np.asarray(w.cyl_radius)[np.asarray(w.cyl_mask)], 1.0)
        gaps.append(_nn_gaps(_outlines_2d(w)))
    g = np.concatenate(gaps)
    # docs/results/pillars_gaps.md (seeds 0-99): min 2.50, median 2.87, mean 2.98, max 5.41 m
    assert g.min() >= scenarios.PILLARS_MIN_GAP - 0.01, g.min()
    assert 2.6 < np.median(g) < 3.2 and 2.7 < g.mean() < 3.3, np.percentile(g, [0, 50, 100])
    assert np.mean(g <= 3.5) > 0.8
    assert all(30 <= nb + nc <= 64 for nb, nc in counts)


def test_pillars_gaps_script_agrees_with_dense_outlines():
    """The documented gap table's exact 2D gaps equal the dense-outline gaps (to 1 cm)."""
    from goflock_jax.studies import pillars_gaps

    for seed, layout in ((0, "random"), (1, "lattice")):
        w = scenarios.pillars(seed, layout=layout)
        np.testing.assert_allclose(
            pillars_gaps.nearest_gaps(w), _nn_gaps(_outlines_2d(w)), atol=0.01
        )


def test_pillars_random_is_a_poisson_disk_field():
    """Centres inside the field, bounding circles >= 2 m + 2.5 m apart; the same seed gives the
    same field, another seed another one; fixed capacity; the lattice layout stays available."""
    w = scenarios.pillars(7)
    c = np.concatenate([np.asarray(w.box_center)[np.asarray(w.box_mask), :2],
                        np.asarray(w.cyl_center)[np.asarray(w.cyl_mask)]])  # fmt: skip
    d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(len(c)) * 1e9
    assert d.min() >= scenarios.PILLAR_DIAGONAL + scenarios.PILLARS_MIN_GAP - 1e-5
    assert np.all((c[:, 0] >= 12) & (c[:, 0] <= 42) & (np.abs(c[:, 1]) <= 15))
    again = scenarios.pillars(7)
    for name in world_lib._fields():
        np.testing.assert_array_equal(
            np.asarray(getattr(w, name)), np.asarray(getattr(again, name))
        )
    assert not np.array_equal(np.asarray(scenarios.pillars(8).cyl_center), np.asarray(w.cyl_center))
    assert (
        w.capacity == scenarios.PILLARS_CAPACITY == scenarios.pillars(7, layout="lattice").capacity
    )
    # The lattice: ~40 obstacles on rows 4.5 m apart along x (5.2 m · √3/2), ±0.5 m jitter.
    lat = scenarios.pillars(7, layout="lattice")
    assert 36 <= int(lat.box_mask.sum() + lat.cyl_mask.sum()) <= 44
    with pytest.raises(ValueError, match="layout"):
        scenarios.pillars(0, layout="hex")
    # every pillar world is valid (starts clear of obstacles, goal inside the bounds)
    for seed in range(3):
        world_lib.validate_world(scenarios.pillars(seed))


def test_run_keys_are_fold_in_run_by_run():
    from goflock_jax.experiment import run_keys

    base = jax.random.PRNGKey(11)
    runs = [0, 1, 7, 4096, 2**31 - 1]
    want = np.stack([np.asarray(jax.random.fold_in(base, r)) for r in runs])
    np.testing.assert_array_equal(np.asarray(run_keys(base, runs)), want)


def _dart_throwing_reference(rng, min_distance, n_darts, x_range, y_range, cap):
    """Dart throwing as its definition reads: each dart tested in turn against the kept set."""
    darts = rng.uniform([x_range[0], y_range[0]], [x_range[1], y_range[1]], (n_darts, 2))
    kept = []
    for p in darts:
        if len(kept) == cap:
            break
        if all((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 >= min_distance**2 for q in kept):
            kept.append(p)
    return np.array(kept).reshape(-1, 2)


@pytest.mark.parametrize(
    "min_distance, n_darts, cap", [(4.5, 4000, 64), (4.5, 300, 64), (2.0, 4000, 25), (30.0, 50, 9)]
)
def test_poisson_disk_centres_equals_dart_throwing_one_by_one(min_distance, n_darts, cap):
    """The vectorised sample is the one-dart-at-a-time sample, bit for bit (cap reached or
    not, the field saturated or not)."""
    for seed in range(3):
        args = (min_distance, n_darts, (12.0, 42.0), (-15.0, 15.0), cap)
        got = scenarios.poisson_disk_centres(np.random.default_rng(seed), *args)
        want = _dart_throwing_reference(np.random.default_rng(seed), *args)
        np.testing.assert_array_equal(got, want)


def test_start_formations():
    """planar: one altitude layer (±0.2 m); cluster3d: the centre and 8 corners of a cube whose
    body diagonal is 2 x spacing, so every drone is `spacing` from the central one."""
    off = scenarios.bcc_offsets(9, 2.75)
    a = 2 * 2.75 / math.sqrt(3)
    np.testing.assert_allclose(off[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.sort(np.abs(off[1:]), axis=0), np.full((8, 3), a / 2))
    np.testing.assert_allclose(np.linalg.norm(off[1:], axis=1), 2.75)
    for gen in (scenarios.wall, scenarios.pillar, scenarios.pillars, scenarios.forest):
        flat, cube = gen(3), gen(3, formation="cluster3d")
        z_flat, z_cube = np.asarray(flat.starts)[:, 2], np.asarray(cube.starts)[:, 2]
        assert np.ptp(z_flat) <= 0.4 + 1e-6
        assert np.ptp(z_cube) > a - 0.4 - 1e-6
        s = np.asarray(cube.starts)
        dist = np.linalg.norm(s[:, None] - s[None], axis=-1) + np.eye(len(s)) * 1e9
        assert dist.min() > 2.0
        world_lib.validate_world(cube)
        np.testing.assert_array_equal(np.asarray(cube.goal), np.asarray(flat.goal))
    with pytest.raises(ValueError, match="formation"):
        scenarios.wall(0, formation="sphere")


def _canopy_cover(w, cell=0.1):
    xs = np.arange(*scenarios.FOREST_AREA_X, cell) + cell / 2
    ys = np.arange(*scenarios.FOREST_AREA_Y, cell) + cell / 2
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    covered = np.zeros(X.shape, bool)
    for i in np.flatnonzero(w.ell_mask):
        c, e = np.asarray(w.ell_center[i]), np.asarray(w.ell_radii[i])
        if c[2] >= scenarios.CANOPY_MIN_Z:
            covered |= ((X - c[0]) / e[0]) ** 2 + ((Y - c[1]) / e[1]) ** 2 < 1
    return covered.mean()


@pytest.mark.parametrize("layout", [0, 1])
def test_forest_cover_gaps_and_layout(layout):
    w = scenarios.forest(0, layout=layout)
    other = scenarios.forest(5, layout=layout)
    # the layout fixes the obstacles, the seed the starts and goal
    for k in ["cyl_center", "cyl_radius", "cyl_z", "ell_center", "ell_radii", "box_center"]:
        np.testing.assert_array_equal(np.asarray(getattr(w, k)), np.asarray(getattr(other, k)))
    assert not np.array_equal(np.asarray(w.starts), np.asarray(other.starts))
    assert not np.array_equal(
        np.asarray(w.cyl_center), np.asarray(scenarios.forest(0, layout=1 - layout).cyl_center)
    )
    cover = _canopy_cover(w)
    assert 0.17 < cover < 0.33, cover  # measured: 0.239 (layout 0), 0.255 (layout 1)
    # cross-check on a rasterised slab of canopy heights: a column is covered when any voxel is
    origin = jnp.array([scenarios.FOREST_AREA_X[0], scenarios.FOREST_AREA_Y[0], 4.0])
    occ = RASTERIZE(w, origin, 0.5, (80, 60, 20), 0.0)
    assert abs(float(np.asarray(occ).any(-1).mean()) - cover) < 0.05
    dg = _delaunay_gaps(_outlines_2d(w, canopy=True))
    assert np.mean((dg >= 2.5) & (dg <= 5.0)) > 0.7, np.percentile(dg, [0, 10, 50, 90])
    assert 2.5 < np.median(dg) < 4.5
    # canopies, trunks, bushes and ground within the stated ranges
    ell = np.asarray(w.ell_radii)[np.asarray(w.ell_mask)]
    ctr = np.asarray(w.ell_center)[np.asarray(w.ell_mask)]
    can = ctr[:, 2] >= scenarios.CANOPY_MIN_Z
    assert np.all((ell[can, :2] >= 1.2) & (ell[can, :2] <= 2.5)) and np.all(
        (ell[can, 2] >= 1.5) & (ell[can, 2] <= 3)
    )
    assert np.all((ctr[can, 2] >= 6) & (ctr[can, 2] <= 11))
    assert np.all((ell[~can] >= 0.5) & (ell[~can] <= 1.5)) and (~can).sum() >= 10
    r = np.asarray(w.cyl_radius)[np.asarray(w.cyl_mask)]
    assert np.all((r >= 0.15) & (r <= 0.35)) and can.sum() == len(r)
    assert abs(float(w.box_center[0, 2] + w.box_size[0, 2] / 2)) < 1e-6  # ground top at z = 0
    for seed in range(4):
        z = np.concatenate(
            [
                np.asarray(scenarios.forest(seed, layout).starts)[:, 2],
                [float(scenarios.forest(seed, layout).goal[2])],
            ]
        )
        assert np.all((z >= 3.0) & (z <= 12.0))
