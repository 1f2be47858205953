"""The native (C++, XLA FFI) planner kernels against their pure-JAX references, bit for bit,
and the depth backend with and without them."""

import itertools
import os
import subprocess
import sys
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import depth_perception, grid_astar, native
from goflock_jax.params import with_settings

pytestmark = pytest.mark.skipif(not native.available(), reason="no C++ compiler: pure-JAX path")

INF = np.float32(np.inf)


def _clutter(rng, shape, density):
    free = rng.uniform(size=shape) > density
    goal = tuple(int(rng.integers(0, s)) for s in shape)
    seed = np.full(shape, INF, np.float32)
    seed[goal] = 0.0
    return jnp.asarray(free | np.isfinite(seed)), jnp.asarray(seed)


def _same(a, b):
    return all(bool(jnp.array_equal(x, y)) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("density", [0.0, 0.2, 0.45])
def test_sweep_cold_and_warm_equal_jax(seed, density):
    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(3, 24, 3))
    free, sd = _clutter(rng, shape, density)
    cold = jnp.full(shape, INF)
    ref = grid_astar._sweep_to_fixed_point_xla(free, sd, cold, 64, False)
    assert _same(native.sweep_to_fixed_point(free, sd, cold, 64, False), ref)
    assert bool(ref[1])
    # warm from the solution: 0 rounds; warm from a loose upper bound (solution + 3): rounds
    for init in (ref[0], ref[0] + 3.0):
        want = grid_astar._sweep_to_fixed_point_xla(free, sd, init, 64, True)
        assert _same(native.sweep_to_fixed_point(free, sd, init, 64, True), want)


def test_sweep_capped_rounds_equal_jax():
    """A maze needs many rounds: with a cap of 1 or 2 the unconverged fields agree as well."""
    free = np.ones((21, 21, 3), bool)
    free[1:-1:2, :, :] = False
    for i in range(1, 21, 2):  # gaps alternate ends: a serpentine corridor
        free[i, 0 if (i // 2) % 2 else -1, :] = True
    free, sd = jnp.asarray(free), jnp.full(free.shape, INF).at[0, 0, 0].set(0.0)
    for cap in (1, 2, 40):
        want = grid_astar._sweep_to_fixed_point_xla(free, sd, jnp.full(free.shape, INF), cap, False)
        got = native.sweep_to_fixed_point(free, sd, jnp.full(free.shape, INF), cap, False)
        assert _same(got, want)
        assert bool(got[1]) == (cap == 40)


def test_sweep_vmapped_traced_flag_equal_jax():
    rng = np.random.default_rng(7)
    frees, seeds = zip(*(_clutter(rng, (12, 9, 5), 0.3) for _ in range(5)), strict=True)
    free, sd = jnp.stack(frees), jnp.stack(seeds)
    cold = grid_astar._sweep_to_fixed_point_xla
    sol = jax.vmap(lambda f, s: cold(f, s, jnp.full(f.shape, INF), 64, False)[0])(free, sd)
    flags = jnp.array([True, False, True, False, True])
    init = jnp.where(flags[:, None, None, None], sol, INF)

    def run(fn):
        return jax.jit(jax.vmap(lambda f, s, i, c: fn(f, s, i, 64, c)))(free, sd, init, flags)

    assert _same(run(native.sweep_to_fixed_point), run(grid_astar._sweep_to_fixed_point_xla))


def _dijkstra(free, source):
    """SciPy's Dijkstra on the 26-connected grid (step costs 1, sqrt 2, sqrt 3) from ``source``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    shape = free.shape
    idx = np.arange(free.size).reshape(shape)
    rows, cols, w = [], [], []
    for o, c in zip(grid_astar._OFFS26, grid_astar._COST26, strict=True):
        src = np.argwhere(free)
        dst = src + o
        ok = np.all((dst >= 0) & (dst < shape), 1)
        src, dst = src[ok], dst[ok]
        ok = free[tuple(dst.T)]
        rows += list(idx[tuple(src[ok].T)])
        cols += list(idx[tuple(dst[ok].T)])
        w += [float(c)] * int(ok.sum())
    graph = coo_matrix((w, (rows, cols)), shape=(free.size, free.size)).tocsr()
    return dijkstra(graph, indices=int(np.ravel_multi_index(source, shape))).reshape(shape)


def test_planner_uses_the_kernel_and_matches_dijkstra():
    """grid_astar.wavefront goes through the kernel and still equals a Dijkstra reference."""
    rng = np.random.default_rng(3)
    free = rng.uniform(size=(14, 11, 6)) > 0.3
    free[0, 0, 0] = True
    ref = _dijkstra(free, (0, 0, 0))
    got = np.asarray(grid_astar.wavefront(jnp.asarray(free), jnp.array([0, 0, 0]), max_rounds=64))
    np.testing.assert_allclose(got[free], ref[free], rtol=1e-5)
    assert np.all(np.isinf(got[~free]))


def test_grids_of_equal_size_and_other_shapes_back_to_back():
    """The kernel keeps scratch buffers between calls: grids of the same cell count but another
    shape, solved one after another in one process, must each still equal Dijkstra."""
    rng = np.random.default_rng(11)
    for shape in [(40, 40, 16), (16, 40, 40), (40, 16, 40), (20, 80, 16), (80, 20, 16),
                  (40, 40, 16), (8, 8, 8), (4, 8, 16), (16, 8, 4)]:  # fmt: skip
        free = rng.uniform(size=shape) > 0.25
        goal = tuple(int(rng.integers(0, s)) for s in shape)
        free[goal] = True
        ref = _dijkstra(free, goal)
        seed = jnp.full(shape, INF).at[goal].set(0.0)
        dist, converged, _ = native.sweep_to_fixed_point(
            jnp.asarray(free), seed, jnp.full(shape, INF), 256, False
        )
        assert bool(converged), shape
        got = np.asarray(dist)
        reach = np.isfinite(ref)
        np.testing.assert_allclose(got[reach], ref[reach], rtol=1e-5, err_msg=str(shape))
        assert np.all(np.isinf(got[~reach])), shape


@pytest.mark.parametrize("seed", range(3))
def test_descend_equal_jax(seed):
    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(4, 20, 3))
    free, sd = _clutter(rng, shape, 0.35)
    dist = grid_astar._sweep_to_fixed_point_xla(free, sd, jnp.full(shape, INF), 64, False)[0]
    blocked = np.argwhere(~np.asarray(free))
    starts = [rng.integers(-3, np.array(shape) + 3) for _ in range(12)]  # incl. outside
    starts += list(blocked[:6])  # inside obstacles: the escape step
    steps = native.descent_steps(dist)
    for s in starts:
        s = jnp.asarray(s, jnp.int32)
        want = grid_astar._descend_path_xla(dist, s, 30)
        assert bool(jnp.array_equal(native.descend_path(dist, s, 30), want)), s
        assert bool(jnp.array_equal(native.descend_path(dist, s, 30, steps), want)), s
    batch = jnp.asarray(np.stack(starts[:5]), jnp.int32)
    want = jax.vmap(lambda s: grid_astar._descend_path_xla(dist, s, 30))(batch)
    for st in (None, steps):
        got = jax.jit(jax.vmap(lambda s, st=st: native.descend_path(dist, s, 30, st)))(batch)
        assert bool(jnp.array_equal(got, want))


@pytest.mark.parametrize("shape", [(23, 17, 12), (5, 7, 1), (1, 1, 1), (3, 40, 2)])
def test_descent_steps_equal_jax(shape):
    """Each cell's step (native, batched) against the pure-JAX twin (`_descend_step` at every
    cell), on distances with ties (integer-valued), +inf cells and a grid with no finite cell;
    the steps of the finite cells move to a neighbour of smaller distance."""
    rng = np.random.default_rng(len(shape) + shape[0])
    free, sd = _clutter(rng, shape, 0.3)
    exact = grid_astar._sweep_to_fixed_point_xla(free, sd, jnp.full(shape, INF), 64, False)[0]
    ties = jnp.where(jnp.isfinite(exact), jnp.floor(exact), INF)
    dists = jnp.stack([exact, ties, jnp.full(shape, INF)])
    got = jax.jit(native.descent_steps)(dists)
    for d, steps in zip(dists, got, strict=True):
        assert bool(jnp.array_equal(steps, grid_astar._descent_steps_xla(d)))
    steps, d = np.asarray(got[0]), np.asarray(exact)
    moving = np.argwhere(steps != grid_astar.STAY)
    if len(moving):
        to = moving + grid_astar._OFFS26[steps[tuple(moving.T)]]
        assert np.all(d[tuple(to.T)] < d[tuple(moving.T)])


def test_descend_unreachable_stays_put():
    dist = jnp.full((5, 5, 5), INF)
    path = native.descend_path(dist, jnp.array([2, 2, 2]), 4)
    assert np.all(np.asarray(path) == 2)


@pytest.mark.parametrize("shape", [(40, 40, 16), (5, 7, 1), (1, 1, 1), (3, 2, 9)])
def test_dilate_equal_jax(shape):
    occ = jnp.asarray(np.random.default_rng(0).uniform(size=shape) > 0.95)
    want = depth_perception._dilate_cube3_xla(occ)
    assert bool(jnp.array_equal(native.dilate_cube3(occ), want))
    assert bool(jnp.array_equal(jax.vmap(native.dilate_cube3)(occ[None])[0], want))


def test_first_hidden_equals_jax_line_of_sight():
    """Segments from random agents to random targets (some outside the grid, some with a skipped
    start): the first hidden target and each single test agree with grid_astar.line_of_sight."""
    rng = np.random.default_rng(5)
    mismatches, n = 0, 61
    t = jnp.linspace(0.0, 1.0, n, dtype=jnp.float32)
    for _ in range(25):
        shape = tuple(int(s) for s in rng.integers(6, 30, 3))
        free = jnp.asarray(rng.uniform(size=shape) > rng.uniform(0.0, 0.3))
        agent = jnp.asarray(rng.uniform(-1, np.array(shape), 3), jnp.float32)
        targets = jnp.asarray(rng.uniform(-3, np.array(shape) + 3, (12, 3)), jnp.float32)
        skip = jnp.asarray(np.where(rng.uniform(size=12) < 0.3, rng.uniform(0, 0.5, 12), 0.0),
                           jnp.float32)  # fmt: skip
        los = jax.vmap(lambda b, s, f=free, a=agent: grid_astar.line_of_sight(f, a, b, n, s))
        vis = np.asarray(jax.jit(los)(targets, skip))
        for n_test in (12, 5):
            hidden = np.flatnonzero(~vis[:n_test])
            want = int(hidden[0]) if hidden.size else 12
            mismatches += int(native.first_hidden(free, agent, targets, skip, t, n_test)) != want
        one = jax.vmap(
            lambda b, s, f=free, a=agent: native.first_hidden(f, a, b[None], s[None], t, 1)
        )
        mismatches += int(np.sum((np.asarray(one(targets, skip)) == 1) != vis))
    assert mismatches == 0


def test_nearest_voxels_equal_jax_whole_and_listed():
    """Sparse maps with full-height columns (trees) and lattice-aligned queries (many ties):
    the same two voxel indices as the pure-JAX whole-window and listed-column searches."""
    from goflock_jax import occupancy as occ_lib

    rng = np.random.default_rng(11)
    cases = []
    for trial in range(16):
        shape = (40, 40, 16) if trial % 4 == 0 else tuple(int(s) for s in rng.integers(4, 20, 3))
        occ = rng.uniform(size=shape) < rng.uniform(0.002, 0.05)
        for _ in range(int(rng.integers(0, 6))):
            occ[rng.integers(0, shape[0]), rng.integers(0, shape[1]), :] = True
        origin = jnp.asarray(np.round(rng.uniform(-5, 5, 3)) * 0.5, jnp.float32)
        a = origin + jnp.asarray(rng.integers(0, shape) * 0.5 + rng.choice([0, 0.25, 0.5], 3),
                                 jnp.float32)  # fmt: skip
        q = a + jnp.linspace(0.0, 1.0, 24)[:, None] * jnp.asarray(rng.uniform(-6, 6, 3),
                                                                  jnp.float32)  # fmt: skip
        cases.append((jnp.asarray(occ), origin, q, bool(trial % 2)))
    got = []
    for occ, origin, q, surface in cases:
        gx, gy, gz = occ_lib._axis_terms(q, origin, 0.5, occ.shape, surface)
        got.append([int(v) for v in native.nearest_voxels(occ, gx, gy, gz)])
    for (occ, origin, q, surface), g in zip(cases, got, strict=True):
        for max_columns in (None, occ.shape[0] * occ.shape[1] // 4):
            search = jax.jit(lambda o, q, org=origin, s=surface, m=max_columns:
                             occ_lib._nearest_voxels(o, org, 0.5, q, s, m, "xla"))  # fmt: skip
            assert [int(v) for v in search(occ, q)] == g


def test_bad_shapes_raise_before_the_call():
    with pytest.raises(ValueError, match="free"):
        native.sweep_to_fixed_point(jnp.ones((4, 4), bool), jnp.zeros((4, 4)), jnp.zeros((4, 4)),
                                    4, False)  # fmt: skip
    with pytest.raises(ValueError, match="seed"):
        native.sweep_to_fixed_point(jnp.ones((4, 4, 4), bool), jnp.zeros((4, 4, 3)),
                                    jnp.zeros((4, 4, 4)), 4, False)  # fmt: skip
    with pytest.raises(ValueError, match="start"):
        native.descend_path(jnp.zeros((4, 4, 4)), jnp.zeros((2,), jnp.int32), 3)
    with pytest.raises(ValueError, match="n_steps"):
        native.descend_path(jnp.zeros((4, 4, 4)), jnp.zeros((3,), jnp.int32), 0)
    with pytest.raises(ValueError, match="targets"):
        native.first_hidden(jnp.ones((4, 4, 4), bool), jnp.zeros(3), jnp.zeros((5, 2)),
                            jnp.zeros(5), jnp.linspace(0, 1, 9), 5)  # fmt: skip
    with pytest.raises(ValueError, match="occ"):
        native.dilate_cube3(jnp.ones((4, 4), bool))
    with pytest.raises(ValueError, match="terms"):
        native.nearest_voxels(jnp.ones((4, 4, 4), bool), jnp.zeros((4, 3)), jnp.zeros((4, 3)),
                              jnp.zeros((3, 3)))  # fmt: skip
    grid = jnp.ones((4, 4, 4), bool)
    with pytest.raises(ValueError, match="cap must be in 1..255"):
        native.clearance(grid, 0)
    with pytest.raises(ValueError, match="cap must be in 1..255"):
        grid_astar.chessboard_clearance(grid, 256, kernels="xla")
    with pytest.raises(ValueError, match="clearance must be uint8"):
        native.first_hidden(grid, jnp.zeros(3), jnp.zeros((5, 3)), jnp.zeros(5),
                            jnp.linspace(0, 1, 9), 5, jnp.zeros((4, 4, 4), jnp.int32))  # fmt: skip
    with pytest.raises(ValueError, match="steps must be uint8"):
        native.descend_path(jnp.zeros((4, 4, 4)), jnp.zeros((3,), jnp.int32), 3,
                            jnp.zeros((4, 4, 3), jnp.uint8))  # fmt: skip
    with pytest.raises(ValueError, match="descent_steps: dist"):
        native.descent_steps(jnp.zeros((4, 4)))
    with pytest.raises(ValueError, match="nearest_sample: points"):
        native.nearest_sample(jnp.zeros((0, 3)), jnp.zeros((2, 8)), jnp.ones(2, bool),
                              jnp.zeros((1, 5)), jnp.ones(1, bool), 1e6)  # fmt: skip
    with pytest.raises(ValueError, match="flock_neighbours: pos"):
        native.flock_neighbours(jnp.zeros((9, 2)), 3)
    with pytest.raises(ValueError, match=r"k = 9 must be an integer in \[0, 9\)"):
        native.flock_neighbours(jnp.zeros((9, 3)), 9)


def test_builds_from_nothing_and_can_be_turned_off(tmp_path):
    """A fresh cache directory gets the library compiled; GOFLOCK_NATIVE=0 runs pure JAX."""
    code = (
        "import jax.numpy as jnp; from goflock_jax import grid_astar, native; "
        "d = grid_astar.wavefront(jnp.ones((6, 6, 3), bool), jnp.array([0, 0, 0])); "
        "print(native.available(), float(d[5, 5, 2]))"
    )
    env = dict(os.environ, GOFLOCK_NATIVE_CACHE=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    flag, value = out.stdout.split()
    assert flag == "True"
    assert abs(float(value) - (2 * np.sqrt(3) + 3 * np.sqrt(2))) < 1e-5  # 2 cube + 3 face diagonals
    assert list(tmp_path.glob("libgoflock_wavefront_*.so"))
    env["GOFLOCK_NATIVE"] = "0"
    off = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert off.returncode == 0, off.stderr
    assert off.stdout.split() == ["False", value]


@pytest.mark.parametrize("perception", ["depth", "known"])
def test_rollout_same_with_native_and_xla_kernels(perception):
    """A flight past a wall with ``Config.kernels`` = "native" and = "xla": bit for bit the
    same trajectory (depth perception: every kernel; known map: the wavefront, descent and
    line of sight)."""

    from goflock_jax import sim

    from helpers import DEPTH_CFG, DEPTH_PARAMS, DEPTH_STARTS, depth_world, far_box, wall_box

    cfg = with_settings(DEPTH_CFG, t_max=2.0, perception=perception)
    world = depth_world([wall_box(x=3.0), far_box()], DEPTH_STARTS, [8.0, 0.5, 2.0])

    def fly(kernels):
        c = with_settings(cfg, kernels=kernels)
        return jax.jit(lambda w, k: sim.rollout(DEPTH_PARAMS, c, w, k))(
            world, jax.random.PRNGKey(3)
        )

    with_kernels = fly("native")
    without = fly("xla")
    for a, b in zip(jax.tree.leaves(with_kernels), jax.tree.leaves(without), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    moved = np.linalg.norm(np.asarray(with_kernels.pos[-1] - world.starts), axis=-1)
    assert np.all(moved > 0.5)


def test_gradients_flow_around_the_kernels():
    """The kernels' outputs are indices and flags: gradients of the points and distances built
    from them (w2..w4, w1) are the pure-JAX path's."""
    from goflock_jax import occupancy as occ_lib

    rng = np.random.default_rng(2)
    occ = jnp.asarray(rng.uniform(size=(12, 10, 6)) < 0.05)
    free = ~occ
    origin = jnp.zeros(3, jnp.float32)

    def loss(p, kernels):
        b = p + jnp.array([2.0, 1.0, 0.3])
        near, seg = occ_lib.nearest_and_segment(occ, origin, 0.5, p, b, kernels=kernels)
        dist = grid_astar.wavefront(free, jnp.array([0, 0, 0]), kernels=kernels)
        goal = jnp.array([11.0, 9.0, 5.0])
        w1 = grid_astar.select_w1(free, dist, p / 0.5, goal, 12, 40, kernels=kernels).w1_cell
        return near.dist + seg.dist + jnp.sum(w1 * p)

    p = jnp.array([2.1, 2.6, 1.2], jnp.float32)
    with_kernels = jax.grad(loss)(p, "native")
    assert np.array_equal(np.asarray(jax.grad(loss)(p, "xla")), np.asarray(with_kernels))
    assert np.all(np.isfinite(np.asarray(with_kernels))) and np.any(np.asarray(with_kernels) != 0)


def test_line_of_sight_sparse_grid_equals_jax():
    """A sparse grid of single blocked cells (a sample that misses one changes the answer), the
    pipeline's 2 samples per cell of the diagonal, short and long segments, skipped starts; t
    ascending and the same samples shuffled: both agree with grid_astar.line_of_sight."""
    rng = np.random.default_rng(11)
    shape = (40, 24, 8)
    n = grid_astar.los_samples(shape)
    t = jnp.linspace(0.0, 1.0, n, dtype=jnp.float32)
    shuffled = jnp.asarray(rng.permutation(np.asarray(t)))
    free = jnp.asarray(rng.uniform(size=shape) > 0.03)
    agents = jnp.asarray(rng.uniform(-1, np.array(shape), (300, 3)), jnp.float32)
    reach = rng.choice([1.5, 6.0, 60.0], (300, 1))
    targets = jnp.asarray(agents + rng.uniform(-1, 1, (300, 3)) * reach, jnp.float32)
    skip = jnp.asarray(np.where(rng.uniform(size=300) < 0.3, rng.uniform(0, 0.5, 300), 0.0),
                       jnp.float32)  # fmt: skip
    vis = jax.jit(jax.vmap(lambda a, b, s: grid_astar.line_of_sight(free, a, b, n, s)))(
        agents, targets, skip
    )
    for ts in (t, shuffled):
        got = jax.jit(
            jax.vmap(lambda a, b, s, ts=ts: native.first_hidden(free, a, b[None], s[None], ts, 1))
        )(agents, targets, skip)
        assert np.array_equal(np.asarray(got) == 1, np.asarray(vis))
    assert 0.2 < float(np.mean(vis)) < 0.9  # both answers occur
    # first_hidden runs the widest form this CPU has: each form the CPU can run on its own,
    # sampling as XLA does (against JAX) and both ways (against NumPy)
    ran = []
    for form in native.LOS_FORMS:
        for ts in (t, shuffled):
            got = native.line_of_sight_form(form, free, agents, targets, skip, ts)
            if got is None:
                continue
            assert np.array_equal(got, np.asarray(vis)), form
            ran.append(form)
            for fused in (False, True):
                want = _numpy_line_of_sight(free, agents, targets, skip, ts, fused)
                got = native.line_of_sight_form(form, free, agents, targets, skip, ts, fused)
                assert np.array_equal(got, want), (form, fused)
    assert "scalar" in ran
    if native.build_flags()[-1] == "-DGOFLOCK_TARGET_CLONES":  # the vector forms are built
        flags = _cpu_flags()
        assert ("avx2" in ran) == ({"avx2", "fma"} <= flags)
        assert ("avx512" in ran) == ("avx512f" in flags)


def _blocks(rng, shape, n_blocks):
    """free bool[shape] with n_blocks random cuboids occupied (open space around them)."""
    free = np.ones(shape, bool)
    for _ in range(n_blocks):
        lo = [int(rng.integers(0, s)) for s in shape]
        hi = [min(s, lo_i + int(rng.integers(1, 5))) for s, lo_i in zip(shape, lo, strict=True)]
        free[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = False
    return free


@pytest.mark.parametrize("shape", [(30, 20, 9), (5, 7, 1), (1, 1, 1), (12, 1, 6)])
@pytest.mark.parametrize("cap", [1, 3, 15, 255])
def test_clearance_is_the_chessboard_distance_capped(shape, cap):
    """native.clearance against SciPy's chessboard distance transform (capped; an all-free grid
    is cap everywhere) and against the pure-JAX twin, on clutter, blocks and an empty grid,
    batched."""
    from scipy import ndimage

    rng = np.random.default_rng(cap)
    grids = [rng.uniform(size=shape) > 0.2, _blocks(rng, shape, 3), np.ones(shape, bool)]
    got = np.asarray(jax.jit(native.clearance, static_argnums=1)(jnp.asarray(np.stack(grids)), cap))
    for free, clear in zip(grids, got, strict=True):
        if free.all():
            want = np.full(shape, cap)
        else:
            want = np.minimum(ndimage.distance_transform_cdt(free, metric="chessboard"), cap)
        assert np.array_equal(clear, want)
        if cap <= 15:  # the twin runs cap rounds
            twin = grid_astar.chessboard_clearance(jnp.asarray(free), cap, kernels="xla")
            assert np.array_equal(np.asarray(twin), clear)


def test_line_of_sight_walked_by_clearance_equals_sampling():
    """The walk by the clearance grid (jumps over samples proven free) gives the answer of every
    sample tested: on single blocked cells, dense clutter, blocks in open space and an empty
    grid; short, long, degenerate and partly outside segments, skipped starts; evenly and
    unevenly spaced samples (the walk's guesses of a jump then miss: each is checked); fused
    samples and not (NumPy), and through first_hidden against grid_astar.line_of_sight (a
    shuffled t, which the walk does not take, too)."""
    rng = np.random.default_rng(5)
    shape = (40, 24, 8)
    n = grid_astar.los_samples(shape)
    t = jnp.linspace(0.0, 1.0, n, dtype=jnp.float32)
    shuffled = jnp.asarray(rng.permutation(np.asarray(t)))
    grids = [rng.uniform(size=shape) > 0.03, rng.uniform(size=shape) > 0.3,
             _blocks(rng, shape, 25), np.ones(shape, bool)]  # fmt: skip
    m = 400
    agents = rng.uniform(-1, np.array(shape), (m, 3)).astype(np.float32)
    agents[:20] = np.round(agents[:20])  # on cell centres
    reach = rng.choice([0.0, 1.5, 6.0, 60.0], (m, 1))
    targets = (agents + rng.uniform(-1, 1, (m, 3)) * reach).astype(np.float32)
    targets[-40:] = np.round(targets[-40:])  # path cells are integers
    skip = np.where(rng.uniform(size=m) < 0.3, rng.uniform(0, 0.5, m), 0.0).astype(np.float32)
    uneven = np.sort(rng.uniform(0, 1, n).astype(np.float32) ** 3)
    uneven[0], uneven[-1] = 0.0, 1.0
    for free in grids:
        for fused, ts in itertools.product((False, True), (t, uneven)):
            want = _numpy_line_of_sight(free, agents, targets, skip, ts, fused)
            got = native.line_of_sight_walked(free, agents, targets, skip, ts, fused)
            assert np.array_equal(got, want), fused
        vis = jax.jit(jax.vmap(lambda a, b, s, f=free: grid_astar.line_of_sight(f, a, b, n, s)))(
            agents, targets, skip
        )
        clear = native.clearance(jnp.asarray(free))
        for ts in (t, shuffled):
            got = jax.jit(jax.vmap(lambda a, b, s, ts=ts, f=free, c=clear: native.first_hidden(
                f, a, b[None], s[None], ts, 1, c
            )))(agents, targets, skip)  # fmt: skip
            assert np.array_equal(np.asarray(got) == 1, np.asarray(vis))
        if not free.all():
            assert 0.05 < float(np.mean(vis)) < 0.95  # both answers occur


def _numpy_line_of_sight(free, agents, targets, skip, t, fused: bool) -> np.ndarray:
    """grid_astar.line_of_sight in NumPy, bool[n]: sample a + t (b - a) as one rounding of the
    exact value (fused; the float64 product of two float32 is exact) or a float32 product and
    sum, rounded to the cell floor(p + 0.5); outside the grid and t < skip count as free."""
    free, t = np.asarray(free), np.asarray(t, np.float32)
    a, b = np.asarray(agents, np.float32), np.asarray(targets, np.float32)
    ab = b - a
    tt = t[None, :, None]
    if fused:
        p = (tt.astype(np.float64) * ab[:, None] + a[:, None]).astype(np.float32)
    else:
        p = tt * ab[:, None] + a[:, None]  # NumPy rounds the float32 product, then the sum
    c = np.floor(p + np.float32(0.5)).astype(np.int64)
    inside = np.all((c >= 0) & (c < np.array(free.shape)), -1)
    c = np.where(inside[..., None], c, 0)
    tested = ~(t[None, :] < np.asarray(skip, np.float32)[:, None]) & inside
    return ~np.any(tested & ~free[c[..., 0], c[..., 1], c[..., 2]], axis=1)


def _cpu_flags() -> set[str]:
    """The CPU's feature names ("avx2", "fma", "avx512f", ...) from /proc/cpuinfo."""
    with open("/proc/cpuinfo") as info:
        for line in info:
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    return set()


def _boxes_and_cylinders(rng, n_box, n_cyl, capacity=8):
    """A random world of yawed boxes and finite vertical cylinders over 24 x 16 x 6 m, padded to
    ``capacity`` slots of each kind, without ellipsoid slots (the native rasterisation's case)."""
    from goflock_jax import world as world_lib

    def yaw():
        return float(rng.choice([0.0, np.pi / 2, rng.uniform(-np.pi, np.pi)]))

    boxes = [{"center": rng.uniform([0, -8, -1], [24, 8, 5]).tolist(),
              "size": rng.uniform(0.1, 4.0, 3).tolist(), "yaw": yaw()}
             for _ in range(n_box)]  # fmt: skip
    cyls = [{"center": rng.uniform([0, -8], [24, 8]).tolist(),
             "radius": float(rng.uniform(0.05, 1.5)),
             "z": sorted(rng.uniform(-1, 7, 2).tolist())} for _ in range(n_cyl)]  # fmt: skip
    w = world_lib.make_world(boxes=boxes, cylinders=cyls, bounds=[[0, -8, 0], [24, 8, 6]],
                             starts=[[1, 0, 1]], goal=[23, 0, 1])  # fmt: skip
    w = world_lib.pad_world(w, (capacity, capacity, 1))
    return world_lib.fit_capacity(w, multiple=capacity, drop_unused=True)


def test_rasterize_equals_jax_including_the_threshold(monkeypatch):
    """Random worlds (yawed boxes, cylinders, padding slots), vmapped: every cell agrees with
    `geometry.rasterize` in JAX at inflations 0 and 0.55 m and, per world, at the float32
    distances of 24 cell centres (as JAX computes them) and the next float above each, where
    the centre's cell turns from free to occupied: one float of difference in a distance there
    shows."""
    from goflock_jax import geometry
    from goflock_jax import world as world_lib

    if native.xla_fuses_multiply_add():
        pytest.skip("XLA's code fuses multiply-adds here: geometry.rasterize runs in JAX")
    shape, cell, n_worlds, n_probe = (40, 28, 10), 0.6, 8, 24

    def raster(kernels):
        return jax.jit(jax.vmap(lambda w, inflate: geometry.rasterize(
            w, geometry.known_grid_origin(w), cell, shape, inflate, None, kernels)))  # fmt: skip

    rng = np.random.default_rng(5)
    worlds = [_boxes_and_cylinders(rng, int(rng.integers(0, 9)), int(rng.integers(0, 9)))
              for _ in range(n_worlds)]  # fmt: skip
    batch = world_lib.stack_worlds(worlds)
    idx = rng.integers(0, shape, (n_worlds, n_probe, 3))
    centres = batch.bounds[:, None, 0, :] + (jnp.asarray(idx, jnp.float32) + 0.5) * np.float32(cell)
    sd = jax.jit(jax.vmap(jax.vmap(geometry.signed_distance, (None, 0))))(batch, centres)
    signed = np.asarray(sd).ravel()
    sd = np.abs(signed)  # a probe inside an obstacle: its depth is the threshold
    probes = jax.tree.map(lambda x: jnp.repeat(x, n_probe, 0), batch)
    probe_cell = (np.arange(n_worlds * n_probe), *idx.reshape(-1, 3).T)
    for inflate, probe_occupied in ((sd, False), (np.nextafter(sd, np.float32(np.inf)), True)):
        want = np.asarray(raster("xla")(probes, jnp.asarray(inflate)))
        got = np.asarray(raster("native")(probes, jnp.asarray(inflate)))
        assert np.array_equal(got, want)
        outside = signed > 0  # the probe's cell sits exactly at the threshold
        assert np.all(want[probe_cell][outside] == probe_occupied) and outside.sum() > 100
    for inflate in (np.zeros(n_worlds, np.float32), np.full(n_worlds, 0.55, np.float32)):
        want = raster("xla")(batch, jnp.asarray(inflate))
        assert np.array_equal(np.asarray(raster("native")(batch, jnp.asarray(inflate))), want)
    hlo = raster("native").lower(batch, jnp.asarray(inflate)).as_text()
    assert "goflock_rasterize" in hlo
    # the reference formulas (GOFLOCK_REFERENCE_GEOMETRY=1) round otherwise: they stay in JAX
    monkeypatch.setattr(geometry, "FLAT_PRIMITIVES", False)
    assert "goflock_rasterize" not in raster("native").lower(batch, jnp.asarray(inflate)).as_text()
    assert 0 < int(np.asarray(want).sum()) < want.size


def test_nearest_sample_of_a_segment_equals_jax():
    """The sample of a segment nearest the obstacles (native: primitives visited nearest first,
    the rest skipped by a bound) against `geometry.signed_distance` at every sample in JAX,
    argmin and min, and `segment_obstacle_closest` whole against its pure-JAX path, bit for
    bit: random worlds with yawed boxes, cylinders and padding (one of padding only), segments
    near and far, through obstacles and degenerate (all samples equal: the first), vmapped."""
    from goflock_jax import geometry
    from goflock_jax import world as world_lib

    if native.xla_fuses_multiply_add():
        pytest.skip("XLA's code fuses multiply-adds here: the samples' distances run in JAX")
    rng = np.random.default_rng(8)
    n_worlds, n_seg = 8, 64
    counts = [(0, 0), (8, 8), (8, 0), (0, 8)] + [tuple(rng.integers(0, 9, 2)) for _ in range(4)]
    worlds = world_lib.stack_worlds([_boxes_and_cylinders(rng, int(b), int(c)) for b, c in counts])
    worlds = world_lib.fit_capacity(worlds, drop_unused=True)  # no ellipsoid slot: native
    a = rng.uniform([0, -8, 0], [24, 8, 6], (n_worlds, n_seg, 3)).astype(np.float32)
    length = rng.choice([0.0, 0.5, 3.0, 30.0], (n_worlds, n_seg, 1))
    b = (a + rng.normal(size=a.shape) * length).astype(np.float32)
    for n_samples in (32, 7):
        ts = jnp.linspace(0.0, 1.0, n_samples, dtype=jnp.float32)

        def both(w, a, b, ts=ts):
            samples = a + ts[:, None] * (b - a)
            sds = jax.vmap(lambda s: geometry.signed_distance(w, s))(samples)
            box, box_mask, cyl, cyl_mask = geometry._native_primitives(w)
            got = native.nearest_sample(samples, box, box_mask, cyl, cyl_mask, geometry.FAR)
            return got, (jnp.argmin(sds).astype(jnp.int32), jnp.min(sds))

        per_world = jax.vmap(both, (None, 0, 0))
        got, want = jax.jit(jax.vmap(per_world))(worlds, jnp.asarray(a), jnp.asarray(b))
        assert np.array_equal(np.asarray(got[0]), np.asarray(want[0]))
        assert np.array_equal(np.asarray(got[1]), np.asarray(want[1]))
        least = np.asarray(want[1])
        assert np.any(least < 0) and np.any(least > 1) and np.any(least == geometry.FAR)
        assert np.all(np.asarray(got[0])[length[..., 0] == 0] == 0)  # ties: the first

    def closest(kernels):
        seg = partial(geometry.segment_obstacle_closest, n_samples=32, kernels=kernels)
        return jax.jit(jax.vmap(jax.vmap(seg, (None, 0, 0)), (0, 0, 0)))

    want = closest("xla")(worlds, jnp.asarray(a), jnp.asarray(b))
    got = closest("native")(worlds, jnp.asarray(a), jnp.asarray(b))
    assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(got, want, strict=True))
    hlo = closest("native").lower(worlds, jnp.asarray(a), jnp.asarray(b)).as_text()
    assert "goflock_nearest_sample" in hlo


@pytest.mark.parametrize("m, k", [(9, 3), (9, 8), (5, 0), (1, 0), (12, 4)])
def test_flock_neighbours_equal_jax_and_a_stable_sort(m, k):
    """The tick's neighbour selection: the native kernel gives apf.flock_neighbours' indices
    (vmapped, and with leading dims of its own) and NumPy's stable argsort of the squared
    distances (nearest first, ties to the lower index). Integer grid positions make many
    exact ties; scaled normal ones none."""
    from goflock_jax import apf

    rng = np.random.default_rng(m * 10 + k)
    # Near-ties: agent 0 at the origin, agents 1 and 2 at offsets (a, b, c) and (a, c, b), the
    # same distance, whose float32 sums (a² + b²) + c² and (a² + c²) + b² often differ, so
    # only the sum in XLA's order picks as the JAX code does.
    permuted = (rng.normal(size=(64, m, 3)) * 3 + 20).astype(np.float32)
    if m >= 3:
        permuted[:, 0] = 0.0
        permuted[:, 1] = rng.normal(size=(64, 3)).astype(np.float32)
        permuted[:, 2] = permuted[:, 1][:, [0, 2, 1]]
        sq = permuted[:, 1].astype(np.float32) ** 2
        assert np.any((sq[:, 0] + sq[:, 1]) + sq[:, 2] != (sq[:, 0] + sq[:, 2]) + sq[:, 1])
    for pos in (
        rng.integers(-1, 2, size=(64, m, 3)).astype(np.float32),
        (rng.normal(size=(64, m, 3)) * 3).astype(np.float32),
        permuted,
    ):
        got = np.asarray(jax.jit(jax.vmap(lambda p: native.flock_neighbours(p, k)))(pos))
        want = np.asarray(jax.jit(jax.vmap(lambda p: apf.flock_neighbours(p, k)))(pos))
        assert got.shape == (64, m, k) and got.dtype == np.int32
        np.testing.assert_array_equal(got, want)
        lead = np.asarray(native.flock_neighbours(pos.reshape(4, 16, m, 3), k))
        np.testing.assert_array_equal(lead.reshape(64, m, k), want)
        for b in range(8):
            for i in range(m):
                d2 = np.sum((pos[b] - pos[b, i]) ** 2, axis=1)
                d2[i] = np.inf
                np.testing.assert_array_equal(got[b, i], np.argsort(d2, kind="stable")[:k])


def test_flock_velocities_and_their_gradients_same_with_native_neighbours():
    """registry.flock_velocities with Config.kernels = "native" (the neighbours by the kernel)
    and = "xla": the same commands and the same gradient with respect to the positions (the
    indices carry none)."""
    from goflock_jax import registry
    from goflock_jax.params import make_config, make_params
    from goflock_jax.types import Percept

    rng = np.random.default_rng(7)
    pos = jnp.asarray(rng.normal(size=(9, 3)) * 2.5, jnp.float32)
    far = jnp.full((9, 3), 1e3, jnp.float32)
    percepts = Percept(w1=pos + 3.0, w2=far, w3=far, w4=far, goal_visible=jnp.zeros(9, bool))
    goal = jnp.array([30.0, 0.0, 1.0])
    params = make_params()

    def command_sum(p, kernels):
        cfg = make_config(kernels=kernels)
        v = registry.flock_velocities(params, "goflock", 3, p, p * 0, percepts, goal, cfg=cfg)
        return jnp.sum(v * jnp.arange(27.0).reshape(9, 3)), v

    (_, v_nat), g_nat = jax.value_and_grad(command_sum, has_aux=True)(pos, "native")
    (_, v_xla), g_xla = jax.value_and_grad(command_sum, has_aux=True)(pos, "xla")
    assert np.array_equal(np.asarray(v_nat), np.asarray(v_xla))
    assert np.array_equal(np.asarray(g_nat), np.asarray(g_xla))
    assert np.any(np.asarray(g_nat) != 0)
