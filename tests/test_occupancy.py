"""occupancy against plain NumPy / SciPy references."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage

from goflock_jax import native
from goflock_jax import occupancy as occ_lib
from goflock_jax import raycast_depth as rd

from helpers import make_world, rays_f64

CAM = rd.Camera(width=32, height=24)
CELL = 0.2
SHAPE = (50, 40, 20)
ORIGIN = np.array([-1.013, -4.027, -0.019], np.float32)  # faces never on voxel boundaries

SCENE = make_world(
    boxes=[((4.0, 0.5, 1.0), (1.0, 2.0, 2.0), 0.0), ((6.5, -2.0, 1.5), (0.6, 2.0, 3.0), 0.5)],
    cyls=[(3.0, -1.5, 0.4, 0.0, 2.5)],
    ells=[((5.5, 2.0, 2.0), (0.5, 0.8, 0.6))],
)
POSES = [
    (np.array([0.0, 0.0, 1.0], np.float32), rd.yaw_pitch_rotation(0.0, 0.0)),
    (np.array([0.5, 1.5, 1.5], np.float32), rd.yaw_pitch_rotation(-0.3, 0.2)),
    (np.array([1.0, -3.0, 1.0], np.float32), rd.yaw_pitch_rotation(0.5, -0.1)),
]

render = jax.jit(rd.render_depth, static_argnums=1)
integrate = jax.jit(occ_lib.integrate_depth, static_argnums=2)


def ref_integrate(log_odds, origin, cell, depth, camera, pos, rot):
    """Explicit loop over pixels, float64; same rule as the module docstring."""
    log_odds = np.array(log_odds, np.float64)
    shape = log_odds.shape
    hits = np.zeros(shape, bool)
    misses = np.zeros(shape, bool)
    rays = rays_f64(camera)
    rot = np.asarray(rot, np.float64)
    pos = np.asarray(pos, np.float64)
    step, margin = cell / 2, cell
    n = math.ceil(camera.far * math.sqrt(1 + camera.tan_half_h**2 + camera.tan_half_v**2) / step)
    ambiguous = []  # voxels of points within 1e-4 m of a voxel face (float32 may disagree)

    def mark(points, target):
        rel = (points - origin) / cell
        idx = np.floor(rel).astype(int)
        near_face = (np.abs(rel - np.round(rel)) * cell < 1e-4).any(axis=-1)
        inside = ((idx >= 0) & (idx < np.array(shape))).all(axis=-1)
        for i, amb in zip(idx[inside], near_face[inside], strict=True):
            target[tuple(i)] = True
            if amb:
                ambiguous.append(tuple(i))

    for r in range(depth.shape[0]):
        for c in range(depth.shape[1]):
            z = float(depth[r, c])
            if not (np.isfinite(z) and camera.near <= z <= camera.far):
                continue
            t_hit = z / rays[r, c, 0]
            d = rot @ rays[r, c]
            mark((pos + t_hit * d)[None], hits)
            t = np.arange(n) * step
            t = t[t < t_hit - margin]
            mark(pos + t[:, None] * d, misses)
    delta = np.where(hits, occ_lib.L_HIT, np.where(misses, occ_lib.L_MISS, 0.0))
    return np.clip(log_odds + delta, occ_lib.L_MIN, occ_lib.L_MAX), ambiguous


def dilate_ambiguous(ambiguous, shape):
    m = np.zeros(shape, bool)
    for i in ambiguous:
        m[i] = True
    return scipy.ndimage.binary_dilation(m, np.ones((3, 3, 3), bool))


def test_integrate_matches_numpy_reference():
    grid = occ_lib.make_grid(SHAPE, CELL, ORIGIN)
    ref = np.zeros(SHAPE)
    ambiguous = []
    for pos, rot in POSES:
        depth = np.asarray(render(SCENE, CAM, pos, rot))
        grid = integrate(grid, depth, CAM, pos, rot)
        ref, amb = ref_integrate(ref, ORIGIN.astype(np.float64), CELL, depth, CAM, pos, rot)
        ambiguous += amb
    got = np.asarray(grid.log_odds)
    differ = ~np.isclose(got, ref, atol=1e-5)
    assert (np.asarray(occ_lib.occupied(grid)) == (ref > 0))[
        ~dilate_ambiguous(ambiguous, SHAPE)
    ].all()
    assert not differ[~dilate_ambiguous(ambiguous, SHAPE)].any()
    assert differ.sum() <= 5
    assert (ref > 0).sum() > 100 and (ref < 0).sum() > 1000


def test_box_surfaces_end_up_occupied():
    """Looking at the -x face of an axis-aligned box: the voxels of that face are occupied, the
    air in front is free, the inside of the box is not occupied (not observed)."""
    world = make_world(boxes=[((5.0, 0.0, 1.0), (2.0, 2.0, 2.0), 0.0)])
    grid = occ_lib.make_grid(SHAPE, CELL, ORIGIN)
    pos = np.array([0.0, 0.0, 1.0], np.float32)
    cam = rd.Camera(width=64, height=48, fov_h=40, fov_v=30)
    depth = render(world, cam, pos, np.eye(3, dtype=np.float32))
    grid = integrate(grid, depth, cam, pos, np.eye(3, dtype=np.float32))
    occ = np.asarray(occ_lib.occupied(grid))
    centers = np.asarray(occ_lib.voxel_centers(SHAPE, ORIGIN, CELL))
    face = (
        (np.abs(centers[..., 0] - 4.0) < CELL / 2)
        & (np.abs(centers[..., 1]) < 0.8)
        & (np.abs(centers[..., 2] - 1.0) < 0.8)
    )
    assert face.sum() > 20 and occ[face].all()
    # Every occupied voxel touches the face x = 4.
    lo = centers[..., 0] - CELL / 2
    assert ((lo[occ] <= 4.0) & (lo[occ] + CELL >= 4.0)).all()
    air = (
        (centers[..., 0] < 3.5)
        & (centers[..., 0] > 1.0)
        & (np.abs(centers[..., 1]) < 0.3)
        & (np.abs(centers[..., 2] - 1.0) < 0.3)
    )
    assert np.asarray(occ_lib.free(grid))[air].all()


def test_inf_and_dropout_never_occupy():
    grid = occ_lib.make_grid(SHAPE, CELL, ORIGIN)
    pos, rot = POSES[0]
    all_inf = jnp.full((CAM.height, CAM.width), jnp.inf)
    g1 = integrate(grid, all_inf, CAM, pos, rot)
    np.testing.assert_array_equal(np.asarray(g1.log_odds), 0.0)
    # Out-of-range finite values, NaN-free garbage below near: also ignored.
    junk = jnp.full((CAM.height, CAM.width), 0.05).at[:4].set(50.0)
    np.testing.assert_array_equal(np.asarray(integrate(grid, junk, CAM, pos, rot).log_odds), 0.0)
    # Dropout: the occupied set is a subset of the one without dropout, never new voxels.
    depth = render(SCENE, CAM, pos, rot)
    clean = integrate(grid, depth, CAM, pos, rot)
    noisy_cam = rd.Camera(width=32, height=24, dropout_prob=0.5)
    dropped = rd.apply_depth_noise(depth, noisy_cam, jax.random.PRNGKey(3))
    assert np.isinf(np.asarray(dropped)).sum() > np.isinf(np.asarray(depth)).sum() + 50
    g2 = integrate(grid, dropped, noisy_cam, pos, rot)
    occ_clean, occ_drop = np.asarray(occ_lib.occupied(clean)), np.asarray(occ_lib.occupied(g2))
    assert occ_drop.sum() > 0 and not (occ_drop & ~occ_clean).any()
    # An already mapped obstacle survives an all-inf frame (e.g. camera closer than near).
    np.testing.assert_array_equal(
        np.asarray(integrate(clean, all_inf, CAM, pos, rot).log_odds), np.asarray(clean.log_odds)
    )


def test_log_odds_clamped_and_stride():
    grid = occ_lib.make_grid(SHAPE, CELL, ORIGIN)
    pos, rot = POSES[0]
    depth = render(SCENE, CAM, pos, rot)
    for _ in range(6):
        grid = integrate(grid, depth, CAM, pos, rot)
    lo = np.asarray(grid.log_odds)
    assert lo.max() == pytest.approx(occ_lib.L_MAX) and lo.min() == pytest.approx(occ_lib.L_MIN)
    sub = jax.jit(occ_lib.integrate_depth, static_argnums=2, static_argnames="pixel_stride")
    g = sub(occ_lib.make_grid(SHAPE, CELL, ORIGIN), depth, CAM, pos, rot, pixel_stride=2)
    full = np.asarray(
        occ_lib.occupied(integrate(occ_lib.make_grid(SHAPE, CELL, ORIGIN), depth, CAM, pos, rot))
    )
    half = np.asarray(occ_lib.occupied(g))
    assert 0 < half.sum() < full.sum()


def test_recenter_shifts_by_whole_cells():
    rng = np.random.default_rng(0)
    lo = rng.normal(size=SHAPE).astype(np.float32)
    grid = occ_lib.VoxelGrid(jnp.asarray(lo), jnp.asarray(ORIGIN), CELL)
    moved = jax.jit(occ_lib.recenter)(grid, ORIGIN + np.array([3 * CELL + 0.02, -2 * CELL, 0.0]))
    np.testing.assert_allclose(
        np.asarray(moved.origin), ORIGIN + [3 * CELL, -2 * CELL, 0], atol=1e-5
    )
    want = np.zeros(SHAPE, np.float32)
    want[:-3, 2:] = lo[3:, :-2]
    np.testing.assert_array_equal(np.asarray(moved.log_odds), want)


@pytest.mark.parametrize("radius_cells", [0.0, 0.99, 1.0, 1.5, 2.0, 2.9, 3.0])
def test_inflate_equals_scipy(radius_cells):
    rng = np.random.default_rng(int(radius_cells * 10))
    occ = rng.random((17, 13, 9)) < 0.02
    occ[0, 0, 0] = occ[-1, 6, 8] = True  # edges and corners
    struct = np.zeros((2 * int(radius_cells) + 1,) * 3, bool)
    r = int(radius_cells)
    for i, j, k in occ_lib.ball_offsets(radius_cells):
        struct[i + r, j + r, k + r] = True
    ref = scipy.ndimage.binary_dilation(occ, struct) if r else occ
    np.testing.assert_array_equal(np.asarray(occ_lib.inflate(occ, radius_cells)), ref)
    # Metres with a cell size, and a traced radius bounded by max_radius_cells (below one cell:
    # the lax.cond fast path).
    np.testing.assert_array_equal(np.asarray(occ_lib.inflate(occ, radius_cells * 0.25, 0.25)), ref)
    traced = jax.jit(lambda o, d: occ_lib.inflate(o, d, 0.25, max_radius_cells=4))
    np.testing.assert_array_equal(np.asarray(traced(occ, radius_cells * 0.25)), ref)


def test_ball_offsets_are_a_ball():
    o = occ_lib.ball_offsets(2.0)
    assert len(o) == 33  # 1 + 6 + 12 + 8 + 6 (|o|^2 in {0, 1, 2, 3, 4})
    assert len(occ_lib.ball_offsets(0.4)) == 1


def np_nearest(occ, origin, cell, p, surface):
    best, best_pt = np.inf, None
    for idx in zip(*np.nonzero(occ), strict=True):
        lo = origin + np.array(idx) * cell
        pt = np.clip(p, lo, lo + cell) if surface else lo + cell / 2
        d = np.linalg.norm(p - pt)
        if d < best:
            best, best_pt = d, pt
    return best_pt, best


def np_dist_many(occ, origin, cell, q, surface):
    """Vectorised brute force: distance from each of q [n,3] to the nearest occupied voxel."""
    lo = origin + np.argwhere(occ) * cell  # [V,3]
    pt = np.clip(q[:, None], lo, lo + cell) if surface else (lo + cell / 2)[None]
    return np.linalg.norm(q[:, None] - pt, axis=-1).min(axis=1)


@pytest.fixture(params=["native", "xla"])
def kernels(request):
    """Run a test on the native kernels (where available) and on the pure-JAX path."""
    if request.param == "native" and not native.available():
        pytest.skip("no native kernels here")
    return request.param


# max_columns: None = whole window; 40 >= the ~20 occupied columns of these maps = listed
# columns; 5 = too few, falls back to the whole window.
@pytest.mark.parametrize("max_columns", [None, 40, 5])
@pytest.mark.parametrize("surface", [True, False])
def test_nearest_occupied_equals_brute_force(surface, max_columns, kernels):
    rng = np.random.default_rng(1)
    shape, cell, origin = (12, 10, 6), 0.5, np.array([-1.0, -2.0, 0.0])
    occ = rng.random(shape) < 0.03
    assert 5 < np.any(occ, -1).sum() <= 40
    f = jax.jit(
        lambda o, org, p, s: occ_lib.nearest_occupied(o, org, cell, p, s, max_columns, kernels),
        static_argnums=3,
    )
    for p in rng.uniform([-2, -3, -1], [7, 4, 4], (20, 3)):
        want_pt, want_d = np_nearest(occ, origin, cell, p, surface)
        pt, d = f(occ, origin.astype(np.float32), p.astype(np.float32), surface)
        assert float(d) == pytest.approx(want_d, abs=1e-5)
        np.testing.assert_allclose(np.asarray(pt), want_pt, atol=1e-5)
    # Inside an occupied voxel (surface mode): distance 0, point = p.
    i = np.argwhere(occ)[0]
    p = origin + (i + 0.3) * cell
    if surface:
        pt, d = f(occ, origin, p, True)
        assert float(d) == 0.0
        np.testing.assert_allclose(np.asarray(pt), p, atol=1e-6)
    # Empty map: far placeholder.
    pt, d = f(np.zeros(shape, bool), origin, p, surface)
    assert float(d) == occ_lib.FAR and np.asarray(pt)[0] > 1e5


@pytest.mark.parametrize("max_columns", [None, 40, 5])
def test_segment_nearest_occupied(max_columns, kernels):
    rng = np.random.default_rng(2)
    shape, cell, origin = (12, 10, 6), 0.5, np.array([-1.0, -2.0, 0.0])
    occ = rng.random(shape) < 0.03
    assert 5 < np.any(occ, -1).sum() <= 40
    f = jax.jit(
        lambda o, org, a, b, n, s: occ_lib.segment_nearest_occupied(o, org, cell, a, b, n, s,
                                                               max_columns, kernels),
        static_argnums=(4, 5),
    )  # fmt: skip
    n = 16
    for a, b in rng.uniform([-2, -3, -1], [7, 4, 4], (10, 2, 3)):
        for surface in (True, False):
            w3, w4, d = (np.asarray(x) for x in f(occ, origin, a, b, n, surface))
            samples = a + np.linspace(0, 1, n)[:, None] * (b - a)
            sampled = min(np_nearest(occ, origin, cell, q, surface)[1] for q in samples)
            dense = a + np.linspace(0, 1, 1001)[:, None] * (b - a)
            exact = np_dist_many(occ, origin, cell, dense, surface).min()  # >= the true one
            half_gap = 0.5 * np.linalg.norm(b - a) / (n - 1)
            assert exact - 0.5 * np.linalg.norm(b - a) / 1000 - 1e-5 <= d <= sampled + 1e-5
            assert d <= exact + half_gap + 1e-5
            # w4 on the segment, nearest to w3; w3 an occupied point (cube / centre).
            s = np.dot(w4 - a, b - a) / np.dot(b - a, b - a)
            assert -1e-5 <= s <= 1 + 1e-5
            np.testing.assert_allclose(np.linalg.norm(w4 - a - s * (b - a)), 0, atol=1e-4)
            assert abs(np.linalg.norm(w3 - w4) - d) < 1e-5
            _, d_w3 = np_nearest(occ, origin, cell, w3, surface)
            assert d_w3 < 1e-4
    w3, w4, d = f(np.zeros(shape, bool), origin, a, b, n, True)
    assert float(d) == occ_lib.FAR


def test_listed_columns_pick_the_same_voxels_as_the_whole_window(kernels):
    """Ties included: a lattice of equidistant voxels, queried from symmetric points."""
    shape, cell, origin = (10, 8, 6), 0.5, np.zeros(3, np.float32)
    occ = np.zeros(shape, bool)
    occ[2::4, 1::3, 1::2] = True  # many voxels at equal distances from lattice-aligned points
    f = jax.jit(
        lambda a, b, m: occ_lib.nearest_and_segment(occ, origin, cell, a, b, 9, True, m, kernels),
        static_argnums=2,
    )
    rng = np.random.default_rng(3)
    points = np.concatenate([rng.uniform(-1, 5, (20, 2, 3)), np.full((1, 2, 3), 1.5)])
    for a, b in points.astype(np.float32):
        whole, listed = f(a, b, None), f(a, b, 30)
        for x, y in zip(jax.tree.leaves(whole), jax.tree.leaves(listed), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_vmap_over_drones():
    """One map per drone: integrate is vmappable over (grid, depth, pose)."""
    grids = jax.vmap(lambda o: occ_lib.make_grid(SHAPE, CELL, o))(jnp.stack([ORIGIN] * 3))
    pos = jnp.stack([p for p, _ in POSES])
    rot = jnp.stack([r for _, r in POSES])
    depth = jax.jit(jax.vmap(lambda p, r: rd.render_depth(SCENE, CAM, p, r)))(pos, rot)
    f = jax.jit(jax.vmap(lambda g, d, p, r: occ_lib.integrate_depth(g, d, CAM, p, r)))
    out = f(grids, depth, pos, rot)
    for i in range(3):
        one = integrate(occ_lib.make_grid(SHAPE, CELL, ORIGIN), depth[i], CAM, pos[i], rot[i])
        np.testing.assert_array_equal(np.asarray(out.log_odds[i]), np.asarray(one.log_odds))
