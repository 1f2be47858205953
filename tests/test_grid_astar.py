"""grid_astar against independent oracles: SciPy Dijkstra on an explicit 26-connected graph for
the wavefront, a NumPy sampler for line of sight, and geometric cases for w1."""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from goflock_jax import grid_astar

SHAPES = [(8, 9, 5), (16, 16, 6)]

_wavefront = jax.jit(grid_astar.wavefront, static_argnames="max_rounds")
_from_seeds = jax.jit(grid_astar.wavefront_from_seeds, static_argnames="max_rounds")
_descend = jax.jit(grid_astar.descend_path, static_argnames="n_steps")
_select_w1 = jax.jit(grid_astar.select_w1, static_argnames=("n_steps", "n_los_samples"))
_los = jax.jit(grid_astar.line_of_sight, static_argnames="n_samples")


# ----------------------------------------------------------------------------------------------
# Oracles


def _graph(free, extra_sources=None):
    """Explicit 26-connected graph over free cells (float64 weights); optional virtual source
    (the last node) with edges ``{cell_flat_index: weight}``."""
    n = free.size
    idx = np.arange(n).reshape(free.shape)
    rows, cols, w = [], [], []
    for o in itertools.product((-1, 0, 1), repeat=3):
        if o == (0, 0, 0):
            continue
        a = tuple(slice(max(0, -d), s - max(0, d)) for d, s in zip(o, free.shape, strict=True))
        b = tuple(slice(max(0, d), s - max(0, -d)) for d, s in zip(o, free.shape, strict=True))
        m = free[a] & free[b]
        rows.append(idx[a][m])
        cols.append(idx[b][m])
        w.append(np.full(int(m.sum()), math.sqrt(sum(x * x for x in o))))
    size = n
    if extra_sources is not None:
        size = n + 1
        keys = np.array(list(extra_sources), dtype=np.int64)
        rows.append(np.full(len(keys), n))
        cols.append(keys)
        w.append(np.array([extra_sources[k] for k in keys], dtype=np.float64))
    rows, cols, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    return coo_matrix((w, (rows, cols)), shape=(size, size)).tocsr()


def _dijkstra(free, goal):
    g = _graph(free)
    return dijkstra(g, indices=np.ravel_multi_index(goal, free.shape)).reshape(free.shape)


def _dijkstra_multi(free, sources):
    """sources: {flat_index: seed_cost}; virtual source with edges seed_cost + 1, minus 1 (csgraph
    drops explicit zero weights)."""
    g = _graph(free, {k: v + 1.0 for k, v in sources.items()})
    d = dijkstra(g, indices=free.size)[: free.size] - 1.0
    return d.reshape(free.shape)


def _assert_dist_equal(d, ref):
    d = np.asarray(d, np.float64)
    np.testing.assert_array_equal(np.isinf(d), np.isinf(ref))
    fin = np.isfinite(ref)
    np.testing.assert_allclose(d[fin], ref[fin], rtol=1e-5, atol=1e-5)


def _random_free(rng, shape, density):
    return rng.random(shape) >= density


def _maze(shape=(15, 8, 2)):
    """Serpentine maze: walls at odd x with a gap alternately at the low and the high y end."""
    free = np.ones(shape, bool)
    for n, x in enumerate(range(1, shape[0], 2)):
        free[x] = False
        free[x, 0 if n % 2 == 0 else shape[1] - 1] = True
    return free


# ----------------------------------------------------------------------------------------------
# Wavefront


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("density", [0.0, 0.2, 0.4, 0.6])
@pytest.mark.parametrize("seed", [0, 1])
def test_wavefront_matches_dijkstra(shape, density, seed):
    rng = np.random.default_rng(seed + int(100 * density))
    free = _random_free(rng, shape, density)
    goal = tuple(int(rng.integers(0, s)) for s in shape)
    free[goal] = True
    d = _wavefront(jnp.asarray(free), jnp.asarray(goal), max_rounds=64)
    assert d.dtype == jnp.float32 and d.shape == shape
    _assert_dist_equal(d, _dijkstra(free, goal))
    assert float(d[goal]) == 0.0


def test_wavefront_occupied_goal_is_seeded():
    rng = np.random.default_rng(7)
    free = _random_free(rng, (8, 9, 5), 0.2)
    goal = (4, 4, 2)
    free[goal] = False
    d = _wavefront(jnp.asarray(free), jnp.asarray(goal), max_rounds=64)
    free_ref = free.copy()
    free_ref[goal] = True
    _assert_dist_equal(d, _dijkstra(free_ref, goal))


def test_wavefront_maze_exact_and_long():
    free = _maze()
    goal = (0, 7, 0)
    d = _wavefront(jnp.asarray(free), jnp.asarray(goal), max_rounds=64)
    ref = _dijkstra(free, goal)
    _assert_dist_equal(d, ref)
    assert ref[-1, 0, 0] > 50  # the maze really is long


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_multi_seed_matches_dijkstra(shape, seed):
    rng = np.random.default_rng(seed)
    free = _random_free(rng, shape, 0.3)
    n_src = 1 + seed * 2
    flat = rng.choice(free.size, size=n_src, replace=False)
    costs = rng.uniform(0.0, 6.0, size=n_src)
    seed_cost = np.full(shape, np.inf, np.float32)
    seed_cost.reshape(-1)[flat] = costs
    res = _from_seeds(jnp.asarray(free), jnp.asarray(seed_cost), max_rounds=64)
    assert bool(res.converged)
    free_ref = free | np.isfinite(seed_cost)  # seeds are treated as free
    sources = dict(zip(flat.tolist(), costs.tolist(), strict=True))
    _assert_dist_equal(res.dist, _dijkstra_multi(free_ref, sources))


def test_converged_flag_and_rounds():
    free = _maze()
    seed = np.full(free.shape, np.inf, np.float32)
    seed[0, 7, 0] = 0.0
    f, s = jnp.asarray(free), jnp.asarray(seed)
    for cap in (1, 2):
        res = _from_seeds(f, s, max_rounds=cap)
        assert not bool(res.converged)
        assert int(res.rounds) == cap
    full = _from_seeds(f, s, max_rounds=64)
    assert bool(full.converged)
    assert 2 <= int(full.rounds) < 64
    # Started from its own solution, the solver runs no round at all.
    again = grid_astar.sweep_to_fixed_point(f, s, full.dist, 64)
    assert bool(again[1]) and int(again[2]) == 0
    np.testing.assert_array_equal(np.asarray(again[0]), np.asarray(full.dist))
    # Without the test of the start (traced flag), one round runs and changes nothing.
    for flag in (False, jnp.bool_(False)):
        unchecked = grid_astar.sweep_to_fixed_point(f, s, full.dist, 64, check_init=flag)
        assert bool(unchecked[1]) and int(unchecked[2]) == 1
        np.testing.assert_array_equal(np.asarray(unchecked[0]), np.asarray(full.dist))
    # Capped result is an upper bound of the exact one and wrong somewhere.
    capped = np.asarray(_from_seeds(f, s, max_rounds=2).dist)
    exact = np.asarray(full.dist)
    assert np.all(capped >= exact)
    assert np.any(capped > exact)
    # Open grid converges in few rounds.
    easy = _from_seeds(jnp.ones(free.shape, bool), s, max_rounds=64)
    assert bool(easy.converged) and int(easy.rounds) <= 3


def test_bellman_relax_equals_numpy_26_neighbour_jacobi():
    rng = np.random.default_rng(5)
    shape = (7, 6, 5)
    free = _random_free(rng, shape, 0.3)
    d = np.where(free, rng.uniform(0, 20, shape), np.inf).astype(np.float32)
    seed = np.where(rng.random(shape) > 0.9, rng.uniform(0, 5, shape), np.inf).astype(np.float32)
    pad = np.pad(d, 1, constant_values=np.inf)
    best = np.minimum(d, seed)
    for o in itertools.product((-1, 0, 1), repeat=3):
        if o == (0, 0, 0):
            continue
        sl = tuple(slice(1 + k, 1 + k + n) for k, n in zip(o, shape, strict=True))
        best = np.minimum(best, pad[sl] + np.float32(np.sqrt(np.abs(o).sum())))
    ref = np.where(free, best, np.inf)
    out = np.asarray(grid_astar.bellman_relax(jnp.asarray(d), jnp.asarray(free), jnp.asarray(seed)))
    np.testing.assert_array_equal(out, ref)


def test_vmap_equals_loop_and_no_recompile():
    rng = np.random.default_rng(3)
    shape = (8, 9, 5)
    frees = np.stack([_random_free(rng, shape, 0.3) for _ in range(4)])
    goals = np.stack([[int(rng.integers(0, s)) for s in shape] for _ in range(4)])
    traces = []

    def fn(free, goal):
        traces.append(1)
        return grid_astar.wavefront(free, goal, max_rounds=32)

    batched = jax.jit(jax.vmap(fn))
    out = np.asarray(batched(jnp.asarray(frees), jnp.asarray(goals)))
    for b in range(4):
        one = np.asarray(_wavefront(jnp.asarray(frees[b]), jnp.asarray(goals[b]), max_rounds=32))
        np.testing.assert_array_equal(out[b], one)
    n = len(traces)
    batched(jnp.asarray(frees[::-1]), jnp.asarray(goals[::-1]))
    assert len(traces) == n == 1


def test_goal_seed_inside():
    shape = (8, 9, 5)
    seed = np.asarray(grid_astar.goal_seed(shape, jnp.array([2.4, 7.6, -0.4])))
    assert seed.dtype == np.float32
    assert seed[2, 8, 0] == 0.0
    assert np.isinf(seed).sum() == seed.size - 1


@pytest.mark.parametrize("use_free", [True, False])
@pytest.mark.parametrize("goal", [(30.0, 4.0, 2.0), (-6.5, -3.0, 9.0), (5.0, 20.0, 1.0)])
def test_goal_outside_window_matches_virtual_source(goal, use_free):
    rng = np.random.default_rng(5)
    shape = (16, 16, 6)
    free = _random_free(rng, shape, 0.35)
    g = np.asarray(goal, np.float32)
    seed = grid_astar.goal_seed(shape, jnp.asarray(g), free=jnp.asarray(free) if use_free else None)
    res = _from_seeds(jnp.asarray(free), seed, max_rounds=64)
    assert bool(res.converged)
    # Oracle: virtual source → each (free, if use_free) boundary cell, weight = Euclidean dist.
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    border = np.zeros(shape, bool)
    border[[0, -1]] = border[:, [0, -1]] = border[:, :, [0, -1]] = True
    if use_free:
        border &= free
    eu = np.sqrt(((idx - g.astype(np.float64)) ** 2).sum(-1))
    sources = {int(k): float(eu.reshape(-1)[k]) + 1.0 for k in np.flatnonzero(border)}
    free_ref = free | border
    d_ref = dijkstra(_graph(free_ref, sources), indices=free.size)[: free.size] - 1.0
    _assert_dist_equal(res.dist, d_ref.reshape(shape))


# ----------------------------------------------------------------------------------------------
# Line of sight


def _los_ref(free, a, b, n, skip=0.0):
    for t in np.linspace(0.0, 1.0, n, dtype=np.float32):
        if t < skip:
            continue
        p = a + t * (b - a)
        c = np.floor(p + 0.5).astype(int)
        if np.all(c >= 0) and np.all(c < free.shape) and not free[tuple(c)]:
            return False
    return True


def test_line_of_sight_matches_reference():
    rng = np.random.default_rng(11)
    shape = (16, 16, 6)
    hits = 0
    for trial in range(60):
        free = _random_free(rng, shape, 0.08)
        a = rng.uniform(-2.0, np.array(shape) + 1.0).astype(np.float32)
        b = rng.uniform(-2.0, np.array(shape) + 1.0).astype(np.float32)
        skip = float(rng.choice([0.0, 0.0, 0.1, 0.5]))
        got = bool(_los(jnp.asarray(free), jnp.asarray(a), jnp.asarray(b), 48, skip))
        assert got == _los_ref(free, a, b, 48, skip), trial
        hits += got
    assert 5 < hits < 55  # both outcomes exercised


def test_line_of_sight_skip_start_and_outside():
    free = np.ones((10, 5, 3), bool)
    free[0:2, 2, 1] = False  # agent sits in occupied cell (0, 2, 1)
    a, b = jnp.array([0.0, 2.0, 1.0]), jnp.array([9.0, 2.0, 1.0])
    fr = jnp.asarray(free)
    assert not bool(_los(fr, a, b, 37, 0.0))
    assert not bool(_los(fr, a, b, 37, 0.1))  # 0.9 cell skipped: cell 1 still blocks
    assert bool(_los(fr, a, b, 37, 1.6 / 9.0))
    # Entirely outside the grid counts as free.
    assert bool(_los(fr, jnp.array([-5.0, -5.0, 0.0]), jnp.array([-5.0, 9.0, 0.0]), 16, 0.0))


# ----------------------------------------------------------------------------------------------
# Path descent and w1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_descend_path_decreases_and_reaches_goal(seed):
    rng = np.random.default_rng(seed)
    shape = (16, 16, 6)
    free = _random_free(rng, shape, 0.25)
    goal = (2, 3, 1)
    free[goal] = True
    d = np.asarray(_wavefront(jnp.asarray(free), jnp.asarray(goal), max_rounds=64))
    reach = np.argwhere(np.isfinite(d))
    n_steps = int(np.ceil(d[np.isfinite(d)].max())) + 2
    for start in reach[rng.choice(len(reach), size=5, replace=False)]:
        path = np.asarray(_descend(jnp.asarray(d), jnp.asarray(start), n_steps=n_steps))
        assert path.shape == (n_steps + 1, 3) and path.dtype == np.int32
        np.testing.assert_array_equal(path[0], start)
        vals = d[tuple(path.T)]
        moved = np.any(path[1:] != path[:-1], axis=1)
        assert np.all(vals[1:][moved] < vals[:-1][moved])
        assert np.all(np.abs(path[1:] - path[:-1]) <= 1)
        assert np.all(free[tuple(path.T)])
        np.testing.assert_array_equal(path[-1], goal)


def test_descend_path_escapes_occupied_start():
    free = np.ones((12, 12, 4), bool)
    free[4:8, 4:8, :] = False  # 4x4 block: its centre cells are 2 away from free space
    goal = (0, 0, 0)
    d = np.asarray(_wavefront(jnp.asarray(free), jnp.asarray(goal)))
    start = np.array([5, 5, 1])
    path = np.asarray(_descend(jnp.asarray(d), jnp.asarray(start), n_steps=20))
    np.testing.assert_array_equal(path[0], start)
    assert free[tuple(path[1])]
    assert np.max(np.abs(path[1] - start)) <= 2
    np.testing.assert_array_equal(path[-1], goal)
    # Nothing finite within reach: stays put.
    d_inf = np.full_like(d, np.inf)
    stay = np.asarray(_descend(jnp.asarray(d_inf), jnp.asarray(start), n_steps=4))
    np.testing.assert_array_equal(stay, np.broadcast_to(start, stay.shape))


def _wall_world():
    """20x20x3 grid, a wall at x = 10 from y = 0 to y = 13 through all z."""
    free = np.ones((20, 20, 3), bool)
    free[10, :14, :] = False
    return free


def _plan(free, agent, goal, n_steps=40, n_los=64):
    seed = grid_astar.goal_seed(free.shape, jnp.asarray(goal, jnp.float32), free=jnp.asarray(free))
    dist = _from_seeds(jnp.asarray(free), seed, max_rounds=32).dist
    res = _select_w1(
        jnp.asarray(free),
        dist,
        jnp.asarray(agent, jnp.float32),
        jnp.asarray(goal, jnp.float32),
        n_steps=n_steps,
        n_los_samples=n_los,
    )
    return res, np.asarray(dist)


def test_select_w1_wall_tangent():
    free = _wall_world()
    agent, goal = np.array([3.0, 5.0, 1.0]), np.array([16.0, 5.0, 1.0])
    res, _ = _plan(free, agent, goal)
    assert bool(res.found) and not bool(res.goal_visible)
    w1 = np.asarray(res.w1_cell)
    assert _los_ref(free, agent, w1, 64)
    # The tangent waypoint hugs the wall's end cell (10, 13) (path rounds it via (10, 14)).
    assert abs(w1[0] - 10.0) <= 1.0 and 13.0 <= w1[1] <= 14.0, w1
    # Farther than any earlier path cell; the next path cell after w1 is not visible.
    path = np.asarray(res.path)
    k = int(np.flatnonzero(np.all(path == w1.astype(int), axis=1))[0])
    nxt = path[k + 1 :][np.any(path[k + 1 :] != path[k], axis=1)]
    assert len(nxt) and not _los_ref(free, agent, nxt[0].astype(np.float32), 64)


def test_select_w1_goal_visible_and_outside():
    free = _wall_world()
    agent = np.array([3.0, 17.0, 1.0])
    goal = np.array([16.0, 17.0, 1.0])
    res, _ = _plan(free, agent, goal)
    assert bool(res.goal_visible) and bool(res.found)
    np.testing.assert_array_equal(np.asarray(res.w1_cell), goal.astype(np.float32))
    # Goal outside the window: never "visible"; w1 is a visible path cell.
    far = np.array([40.0, 5.0, 1.0])
    res, _ = _plan(free, np.array([3.0, 5.0, 1.0]), far)
    assert not bool(res.goal_visible) and bool(res.found)
    assert _los_ref(free, np.array([3.0, 5.0, 1.0]), np.asarray(res.w1_cell), 64)


def test_select_w1_random_in_los():
    rng = np.random.default_rng(4)
    shape = (16, 16, 6)
    for _ in range(4):
        free = _random_free(rng, shape, 0.15)
        agent = rng.uniform(0, np.array(shape) - 1).astype(np.float32)
        goal = rng.uniform(0, np.array(shape) - 1).astype(np.float32)
        free[tuple(np.floor(agent + 0.5).astype(int))] = True
        res, dist = _plan(free, agent, goal)
        w1 = np.asarray(res.w1_cell)
        if bool(res.goal_visible):
            np.testing.assert_array_equal(w1, goal)
        elif bool(res.found):
            assert _los_ref(free, agent, w1, 64)
            assert dist[tuple(w1.astype(int))] < dist[tuple(np.floor(agent + 0.5).astype(int))]


def test_select_w1_is_the_farthest_cell_of_the_visible_prefix():
    """w1 = path[max(j - 1, 1)], j the first path cell the agent does not see (NumPy line of
    sight on every path cell): the early-exit chunked search gives the same cell."""
    rng = np.random.default_rng(8)
    shape, n_los = (24, 24, 6), 64
    depths = []
    for _ in range(30):
        free = _random_free(rng, shape, 0.12)
        agent = rng.uniform(0, np.array(shape) - 1).astype(np.float32)
        goal = np.array([30.0, rng.uniform(0, 23), 2.0], np.float32)  # beyond the window
        free[tuple(np.floor(agent + 0.5).astype(int))] = True
        res, _ = _plan(free, agent, goal, n_steps=40, n_los=n_los)
        if not bool(res.found):
            continue
        path = np.asarray(res.path).astype(np.float32)
        vis = [_los_ref(free, agent, c, n_los) for c in path]
        j = vis.index(False) if False in vis else len(vis)
        depths.append(j)
        np.testing.assert_array_equal(np.asarray(res.w1_cell), path[max(j - 1, 1)])
    assert len(depths) > 20 and min(depths) < grid_astar.LOS_CHUNK < max(depths)  # both loop exits


def test_select_w1_inside_inflation_and_not_found():
    free = _wall_world()
    agent, goal = np.array([10.2, 5.0, 1.0]), np.array([16.0, 2.0, 1.0])  # inside the wall
    res, _ = _plan(free, agent, goal)
    assert bool(res.found)
    w1 = np.asarray(res.w1_cell)
    assert free[tuple(w1.astype(int))] or bool(res.goal_visible)
    # Enclosed agent: no path, fallback to the goal.
    boxed = np.ones((12, 12, 5), bool)
    boxed[3:8, 3:8, :] = False
    boxed[4:7, 4:7, 1:4] = True
    boxed[5, 5, 2] = True
    res, _ = _plan(boxed, np.array([5.0, 5.0, 2.0]), np.array([10.0, 10.0, 2.0]))
    assert not bool(res.found) and not bool(res.goal_visible)
    np.testing.assert_array_equal(np.asarray(res.w1_cell), np.float32([10.0, 10.0, 2.0]))


def test_world_cell_roundtrip():
    origin, cell = jnp.array([-10.0, -5.0, 0.0]), 0.5
    p = jnp.array([[-10.0, -5.0, 0.0], [-9.75, -4.75, 0.25], [3.1, 2.2, 1.7]])
    c = grid_astar.world_to_cell(p, origin, cell)
    np.testing.assert_allclose(np.asarray(c[1]), [0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(c[0]), [-0.5, -0.5, -0.5], atol=1e-6)
    np.testing.assert_allclose(np.asarray(grid_astar.cell_to_world(c, origin, cell)), p, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(grid_astar.nearest_cell(c[2])), [26, 14, 3])
