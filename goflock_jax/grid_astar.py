"""Wavefront (distance-field) planner on a voxel grid, line of sight, path descent and w1.

Conventions
-----------
* A grid is ``free: bool[X, Y, Z]``; array index ``(i, j, k)`` is the cell whose centre sits at
  ``origin + (i + 0.5, j + 0.5, k + 0.5) * cell`` in the world (``origin`` is the min corner).
* *Cell coordinates* are continuous ``float32[3]`` in which integer values are cell centres:
  ``c = (p - origin) / cell - 0.5`` (see :func:`world_to_cell` / :func:`cell_to_world`). The cell
  containing ``c`` is its nearest integer point, ``floor(c + 0.5)``; ``c`` is inside the grid iff
  ``-0.5 <= c < shape - 0.5`` on every axis.
* Distances are path lengths in cell units over the 26-connected grid with step costs 1, √2, √3.
  A step is allowed whenever both of its cells are free (corner cutting allowed).

Everything is pure, ``jit``-able and ``vmap``-able: static shapes, fixed iteration caps (with a
``converged`` flag), no Python control flow on traced values. Outputs are piecewise constant in
positions; callers wrap them in ``stop_gradient``.

Solver
------
:func:`wavefront_from_seeds` solves the Bellman equations ``d = min(seed, min_nbr d[nbr] + c)``
by Gauss-Seidel *slab sweeps*: one round sweeps the X slabs forward then backward (``lax.scan``,
each slab relaxed from the just-updated previous slab through its 9 offset neighbours), then the
same along Y, then along Z through the straight neighbour only. Every one of the 26 step
directions is relaxed in some sweep, so the fixed point of a round is the exact solution
(positive weights); a straight corridor is crossed in one sweep instead of one Jacobi iteration
per cell. No within-slab relaxation is needed: the other axes' sweeps provide it.

Convergence is tested after every round by one Jacobi relaxation of all 26 neighbours at once
(:func:`bellman_relax`, separable: 7 shifted minima, no sequential scan): a field that it leaves
unchanged satisfies the Bellman equations, and an upper bound made of achievable path lengths
that satisfies them is the exact solution. This costs a fraction of the confirming no-change
round it replaces (typical clutter converges in one round, so the confirming round used to be
half the planner's time). Rounds repeat in a ``lax.while_loop`` until the test passes or
``max_rounds`` is hit.
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from goflock_jax import native
from goflock_jax.types import pytree_dataclass

SQRT2 = math.sqrt(2.0)
SQRT3 = math.sqrt(3.0)
INF = float("inf")

# The 26 neighbour offsets and their step costs (float32 constants).
_OFFS26 = np.array(
    [o for o in itertools.product((-1, 0, 1), repeat=3) if o != (0, 0, 0)], dtype=np.int32
)
_COST26 = np.sqrt((_OFFS26**2).sum(1)).astype(np.float32)
# The 5x5x5 neighbourhood used to leave an occupied start cell.
_OFFS125 = np.array(list(itertools.product(range(-2, 3), repeat=3)), dtype=np.int32)
_COST125 = np.sqrt((_OFFS125**2).sum(1)).astype(np.float32)


@pytree_dataclass
class WavefrontResult:
    """Output of :func:`wavefront_from_seeds`.

    dist       f32[X,Y,Z]  path length (cell units) to the nearest seed incl. its seed cost;
                           +inf for occupied and unreachable cells
    converged  bool[]      the last round changed nothing (``dist`` is the exact fixed point)
    rounds     int32[]     sweep rounds performed
    """

    dist: jax.Array
    converged: jax.Array
    rounds: jax.Array


@pytree_dataclass
class W1Result:
    """Output of :func:`select_w1`.

    w1_cell       f32[3]             target waypoint, cell coordinates
    goal_visible  bool[]             the goal is inside the grid and in line of sight
    path          int32[n_steps+1,3] descent path from the agent's cell (path[0])
    found         bool[]             w1 is meaningful: goal visible or a finite path exists
    """

    w1_cell: jax.Array
    goal_visible: jax.Array
    path: jax.Array
    found: jax.Array


# ----------------------------------------------------------------------------------------------
# Coordinates


def world_to_cell(p, origin, cell):
    """World point ``p: f32[...,3]`` (m) → continuous cell coordinates (integers = centres).

    ``origin: f32[3]`` is the grid's min corner (m), ``cell`` the voxel edge (m).
    """
    return ((jnp.asarray(p, jnp.float32) - origin) / cell - 0.5).astype(jnp.float32)


def cell_to_world(c, origin, cell):
    """Continuous cell coordinates ``c: f32[...,3]`` → world point (m); inverse of world_to_cell."""
    return (jnp.asarray(origin, jnp.float32) + (jnp.asarray(c, jnp.float32) + 0.5) * cell).astype(
        jnp.float32
    )


def nearest_cell(c):
    """Index of the cell containing the continuous cell coordinates ``c``: ``floor(c + 0.5)``."""
    return jnp.floor(jnp.asarray(c, jnp.float32) + 0.5).astype(jnp.int32)


def _inside(shape, c):
    """``c: f32[3]`` (cell coords) lies inside a grid of ``shape`` (``-0.5 <= c < n - 0.5``)."""
    n = jnp.asarray(shape, jnp.float32)
    return jnp.all((c >= -0.5) & (c < n - 0.5))


# ----------------------------------------------------------------------------------------------
# Wavefront


def _relax_from_slab(prev, cur, free_slab):
    """Relax slab ``cur: f32[A,B]`` from the adjacent slab ``prev`` via its 9 offset neighbours."""
    a, b = prev.shape
    # Along B: best of the two diagonal neighbours (offsets ±1) and the straight one.
    pb = jnp.pad(prev, ((0, 0), (1, 1)), constant_values=INF)
    q0 = prev
    q1 = jnp.minimum(pb[:, :-2], pb[:, 2:])
    # Along A: straight row and the two neighbouring rows, each already minimised along B.
    q0p = jnp.pad(q0, ((1, 1), (0, 0)), constant_values=INF)
    q1p = jnp.pad(q1, ((1, 1), (0, 0)), constant_values=INF)
    q0a = jnp.minimum(q0p[:-2], q0p[2:])
    q1a = jnp.minimum(q1p[:-2], q1p[2:])
    s2 = jnp.float32(SQRT2)
    cand = jnp.minimum(
        jnp.minimum(q0 + 1.0, q1 + s2), jnp.minimum(q0a + s2, q1a + jnp.float32(SQRT3))
    )
    return jnp.where(free_slab, jnp.minimum(cur, cand), INF)


def _relax_straight(prev, cur, free_slab):
    """Relax slab ``cur`` from the adjacent slab ``prev`` through the straight neighbour only."""
    return jnp.where(free_slab, jnp.minimum(cur, prev + 1.0), INF)


def _sweep_axis0(d, free, relax):
    """Gauss-Seidel sweep of ``d: f32[N,A,B]`` along axis 0, forward then backward."""

    def step(prev, xs):
        cur, fr = xs
        new = relax(prev, cur, fr)
        return new, new

    init = jnp.full(d.shape[1:], INF, d.dtype)
    _, d = lax.scan(step, init, (d, free))
    _, d = lax.scan(step, init, (d, free), reverse=True)
    return d


def _sweep_round(d, free, free_t):
    """One round: 9-neighbour sweeps along X and Y, straight-only sweeps along Z.

    X sweeps relax the 18 steps with dx = ±1, Y sweeps (among others) the 6 with dx = 0,
    dy = ±1, Z sweeps the last 2, (0, 0, ±1); so the round's fixed point is the exact solution.
    (Full 9-neighbour Z sweeps cost ~30 % more and save almost no rounds.) ``free_t`` = free
    transposed to the Y- and Z-sweep layouts.
    """
    d = _sweep_axis0(d, free, _relax_from_slab)
    dy = _sweep_axis0(jnp.transpose(d, (1, 0, 2)), free_t[0], _relax_from_slab)
    d = jnp.transpose(dy, (1, 0, 2))
    dz = _sweep_axis0(jnp.transpose(d, (2, 0, 1)), free_t[1], _relax_straight)
    return jnp.transpose(dz, (1, 2, 0))


def bellman_relax(d, free, seed):
    """One Jacobi relaxation over all 26 neighbours: ``min(d, seed, min_nbr d[nbr] + cost)`` on
    free cells, +inf elsewhere. Separable: the neighbours with k non-zero offset components
    (cost √k) are reached by k nested per-axis minima of the ±1 neighbours, all read as
    slices of one +inf-padded copy."""
    p = jnp.pad(d, 1, constant_values=INF)  # [X+2, Y+2, Z+2]
    c = slice(1, -1)
    z1 = jnp.minimum(p[:, :, :-2], p[:, :, 2:])  # [X+2, Y+2, Z]
    y1 = jnp.minimum(p[:, :-2, c], p[:, 2:, c])  # [X+2, Y, Z]
    yz = jnp.minimum(z1[:, :-2], z1[:, 2:])  # [X+2, Y, Z]
    one = jnp.minimum(jnp.minimum(p[:-2, c, c], p[2:, c, c]), jnp.minimum(y1[c], z1[c, c]))
    two = jnp.minimum(
        jnp.minimum(jnp.minimum(y1[:-2], y1[2:]), jnp.minimum(z1[:-2, c], z1[2:, c])), yz[c]
    )
    three = jnp.minimum(yz[:-2], yz[2:])
    cand = jnp.minimum(jnp.minimum(one + 1.0, two + jnp.float32(SQRT2)), three + jnp.float32(SQRT3))
    return jnp.where(free, jnp.minimum(jnp.minimum(d, seed), cand), INF)


def sweep_to_fixed_point(free, seed, init, max_rounds: int, check_init=True, kernels="auto"):
    """Slab-sweep rounds from ``min(seed, init)`` until :func:`bellman_relax` changes nothing.

    free bool[X,Y,Z] (cells with a finite seed must already be free), seed f32[X,Y,Z],
    init f32[X,Y,Z]: +inf, or any field of achievable path lengths (e.g. a previous solution
    whose paths are all still free), which makes the result exact as well. ``check_init``
    (bool or bool[]): test ``min(seed, init)`` before the first round; pass False when it cannot
    be the solution (a cold start), which saves one relaxation (under ``vmap`` a traced flag
    saves nothing: both branches run). Returns (dist, converged bool[], rounds int32[]: sweep
    rounds run, 0 when ``init`` already was the solution). ``kernels``: "native" (the C++
    kernel), "xla" (pure JAX) or "auto" (``native.resolve``).
    """
    if native.use_native(kernels):
        # Same algorithm, same floats, compiled C++ (goflock_jax.native): bit-equal, faster;
        # no gradient flows through it (its inputs are stop-gradient-ed).
        return native.sweep_to_fixed_point(free, seed, init, max_rounds, check_init)
    return _sweep_to_fixed_point_xla(free, seed, init, max_rounds, check_init)


def _sweep_to_fixed_point_xla(free, seed, init, max_rounds: int, check_init=True):
    """Pure-JAX :func:`sweep_to_fixed_point` (the reference of the native kernel)."""
    d0 = jnp.where(free, jnp.minimum(seed, init), INF)
    free_t = (jnp.transpose(free, (1, 0, 2)), jnp.transpose(free, (2, 0, 1)))

    def checked(d):
        relaxed = bellman_relax(d, free, seed)
        return relaxed, jnp.all(relaxed == d)

    def cond(state):
        _, converged, rounds = state
        return (~converged) & (rounds < max_rounds)

    def body(state):
        d, _, rounds = state
        d, converged = checked(_sweep_round(d, free, free_t))
        return d, converged, rounds + 1

    if check_init is True:
        d, converged = checked(d0)
    elif check_init is False:
        d, converged = d0, jnp.bool_(False)
    else:
        d, converged = lax.cond(check_init, checked, lambda d: (d, jnp.bool_(False)), d0)
    return lax.while_loop(cond, body, (d, converged, jnp.int32(0)))


def wavefront_from_seeds(
    free, seed_cost, max_rounds: int = 32, kernels: str = "auto"
) -> WavefrontResult:
    """Multi-source wavefront: ``dist = min over seeds s of (seed_cost[s] + path length s→cell)``.

    free       bool[X,Y,Z]
    seed_cost  f32[X,Y,Z]   +inf where the cell is not a source; a cell with a finite seed is
                            treated as free (so a goal inside an inflated obstacle still seeds)
    max_rounds static cap on sweep rounds (each round = 6 directional slab sweeps; typical
               clutter needs 1-4 rounds)
    kernels    "native" | "xla" | "auto" (see :func:`sweep_to_fixed_point`)

    Returns :class:`WavefrontResult`; ``dist`` is exact to float32 rounding when ``converged``.
    """
    seed = jnp.asarray(seed_cost, jnp.float32)
    free = jnp.asarray(free, bool) | jnp.isfinite(seed)
    d, converged, rounds = sweep_to_fixed_point(
        free, seed, jnp.full(free.shape, INF), max_rounds, check_init=False, kernels=kernels
    )
    return WavefrontResult(dist=d, converged=converged, rounds=rounds)


def wavefront(free, goal, max_rounds: int = 32, kernels: str = "auto"):
    """Distance field to one goal cell: ``f32[X,Y,Z]`` path lengths in cell units.

    free  bool[X,Y,Z];  goal  int[3] cell index (must be inside the grid).
    Occupied and unreachable cells are +inf, the goal cell 0. An occupied goal cell is treated
    as free (it seeds and the wave leaves it). See :func:`wavefront_from_seeds` for the flag.
    """
    free = jnp.asarray(free, bool)
    goal = jnp.asarray(goal, jnp.int32)
    seed = jnp.full(free.shape, INF, jnp.float32).at[goal[0], goal[1], goal[2]].set(0.0)
    return wavefront_from_seeds(free, seed, max_rounds, kernels).dist


def wavefront_jacobi(free, seed_cost, max_iters: int = 512) -> WavefrontResult:
    """Reference solver: plain Jacobi 26-shift relaxation until no change (slow; for benches).

    Same contract as :func:`wavefront_from_seeds` with ``rounds`` counting Jacobi iterations.
    """
    seed = jnp.asarray(seed_cost, jnp.float32)
    free = jnp.asarray(free, bool) | jnp.isfinite(seed)
    d0 = jnp.where(free, seed, INF)
    nx, ny, nz = free.shape

    def relax(d):
        p = jnp.pad(d, 1, constant_values=INF)
        best = d
        for (ox, oy, oz), c in zip(_OFFS26.tolist(), _COST26.tolist(), strict=True):
            sh = p[1 + ox : 1 + ox + nx, 1 + oy : 1 + oy + ny, 1 + oz : 1 + oz + nz]
            best = jnp.minimum(best, sh + jnp.float32(c))
        return jnp.where(free, best, INF)

    def cond(state):
        _, converged, it = state
        return (~converged) & (it < max_iters)

    def body(state):
        d, _, it = state
        new = relax(d)
        return new, jnp.all(new == d), it + 1

    d, converged, it = lax.while_loop(cond, body, (d0, jnp.bool_(False), jnp.int32(0)))
    return WavefrontResult(dist=d, converged=converged, rounds=it)


def goal_seed(shape, goal_cell, free=None):
    """Seed costs ``f32[X,Y,Z]`` for a goal at continuous cell coordinates ``goal_cell: f32[3]``.

    * Goal inside the grid: its nearest cell gets 0 (the sub-cell offset is ignored), all others
      +inf. That cell seeds even if occupied (see :func:`wavefront_from_seeds`).
    * Goal outside the grid (e.g. beyond a local window): every boundary cell (on any face) gets
      its Euclidean distance (cell units) from its centre to the goal, a straight-line heuristic
      for the unknown space beyond the window. If ``free`` (bool[X,Y,Z]) is given, occupied
      boundary cells are not seeded (otherwise they would be treated as free and let the wave
      through a wall lying on the window's edge).

    ``shape`` is a static tuple (X, Y, Z), e.g. ``free.shape``.
    """
    shape = tuple(int(s) for s in shape)
    g = jnp.asarray(goal_cell, jnp.float32)
    ax = [(jnp.arange(n, dtype=jnp.float32) - g[a]) ** 2 for a, n in enumerate(shape)]
    euclid = jnp.sqrt(ax[0][:, None, None] + ax[1][None, :, None] + ax[2][None, None, :])
    border = np.zeros(shape, bool)
    border[0], border[-1] = True, True
    border[:, 0], border[:, -1] = True, True
    border[:, :, 0], border[:, :, -1] = True, True
    border = jnp.asarray(border)
    if free is not None:
        border = border & jnp.asarray(free, bool)
    outside_seed = jnp.where(border, euclid, INF)
    gi = jnp.clip(nearest_cell(g), 0, jnp.asarray(shape) - 1)
    at = [jnp.arange(n) == gi[a] for a, n in enumerate(shape)]  # separable: no scatter
    inside_seed = jnp.where(at[0][:, None, None] & at[1][None, :, None] & at[2][None, None, :],
                            0.0, INF)  # fmt: skip
    return jnp.where(_inside(shape, g), inside_seed, outside_seed).astype(jnp.float32)


# ----------------------------------------------------------------------------------------------
# Line of sight


def los_samples(shape: tuple[int, int, int]) -> int:
    """Line-of-sight samples for a grid of ``shape`` cells: two per cell along its longest
    diagonal (samples at most half a cell apart on any segment inside the grid)."""
    x, y, z = shape
    return int(2 * (x * x + y * y + z * z) ** 0.5) + 2


def line_of_sight(free, a, b, n_samples: int, skip_start=0.0):
    """All ``n_samples`` points of the segment a→b (cell coords, ends included) are in free cells.

    free       bool[X,Y,Z];  a, b  f32[3] cell coordinates
    n_samples  static int >= 2; sampling misses thin corners unless spacing <= ~0.5 cell, so use
               at least ``2 * max_abs(b - a) + 1`` samples
    skip_start f32[] fraction of the segment at its start that is ignored (samples with
               ``t < skip_start``), for an agent sitting inside an inflated cell
    Each sample is rounded to its nearest cell; cells outside the grid count as free (unknown
    space beyond a local window is not an obstacle). Returns bool[].
    """
    if n_samples < 2:
        raise ValueError(f"line_of_sight: n_samples must be >= 2, got {n_samples}")
    free = jnp.asarray(free, bool)
    a = jnp.asarray(a, jnp.float32)
    b = jnp.asarray(b, jnp.float32)
    t = jnp.linspace(0.0, 1.0, n_samples, dtype=jnp.float32)
    pts = a + t[:, None] * (b - a)
    idx = nearest_cell(pts)
    shape = jnp.asarray(free.shape, jnp.int32)
    inb = jnp.all((idx >= 0) & (idx < shape), -1)
    ic = jnp.clip(idx, 0, shape - 1)
    ok = free[ic[:, 0], ic[:, 1], ic[:, 2]] | ~inb | (t < skip_start)
    return jnp.all(ok)


def chessboard_clearance(free, cap: int = native.CLEARANCE_CAP, kernels: str = "auto"):
    """uint8[X,Y,Z]: per cell the Chebyshev distance in cells to the nearest non-free cell of
    ``free`` bool[X,Y,Z], at most ``cap`` (static, 1..255; cap where the grid has none), 0 on
    non-free cells. Every cell within distance clearance - 1 of a cell is free (cells outside
    the grid count as free, as in :func:`line_of_sight`), which lets the native line of sight
    skip samples (``select_w1``'s ``clearance``)."""
    if not 1 <= int(cap) <= 255:
        raise ValueError(f"chessboard_clearance: cap must be in 1..255, got {cap}")
    if native.use_native(kernels):
        return native.clearance(free, cap)
    return _chessboard_clearance_xla(free, cap)


def _chessboard_clearance_xla(free, cap: int):
    """Pure-JAX :func:`chessboard_clearance`: ``cap`` rounds of d = min(d, min over the
    3 x 3 x 3 neighbourhood of d + 1) from d = where(free, cap, 0)."""
    d = jnp.where(jnp.asarray(free, bool), cap, 0).astype(jnp.int32)

    def grow(_, d):
        pooled = lax.reduce_window(d, cap, lax.min, (3, 3, 3), (1, 1, 1), "SAME")
        return jnp.minimum(d, pooled + 1)

    return lax.fori_loop(0, int(cap), grow, d).astype(jnp.uint8)


# ----------------------------------------------------------------------------------------------
# Path descent


def _gather_padded(dpad, cells, pad):
    return dpad[cells[..., 0] + pad, cells[..., 1] + pad, cells[..., 2] + pad]


def _descend_step(dpad, c):
    """One steepest step from cell ``c``: to the neighbour minimising d[nbr] + cost, if d drops."""
    nbr = c + _OFFS26
    dn = _gather_padded(dpad, nbr, 2)
    k = jnp.argmin(dn + _COST26)
    here = _gather_padded(dpad, c, 2)
    return jnp.where(dn[k] < here, nbr[k], c)


def _escape_step(dpad, c):
    """From an inf cell: jump to the finite cell of the 5x5x5 box minimising d + |offset|."""
    nbr = c + _OFFS125
    score = _gather_padded(dpad, nbr, 2) + _COST125
    k = jnp.argmin(score)
    return jnp.where(jnp.isfinite(score[k]), nbr[k], c)


def descend_path(dist, start, n_steps: int, kernels: str = "auto", steps=None):
    """Descent path ``int32[n_steps+1, 3]`` down ``dist: f32[X,Y,Z]`` from cell ``start: int[3]``.

    path[0] = start. Each step moves to the 26-neighbour minimising ``dist[nbr] + step_cost``
    provided ``dist[nbr] < dist[current]`` (strict decrease, so no cycles), else stays put (at the
    goal/a minimum, or on an inf cell). If ``dist[start]`` is inf (agent inside an inflated
    obstacle) the first step instead jumps to the finite cell of the 5x5x5 neighbourhood
    minimising ``dist + Euclidean offset`` (stays put if there is none). Out-of-grid = inf.
    ``steps`` (optional): :func:`descent_steps` of dist, which the native kernel looks the
    26-neighbour steps up in (the same path); the pure-JAX path ignores it.
    """
    if n_steps < 1:
        raise ValueError(f"descend_path: n_steps must be >= 1, got {n_steps}")
    if native.use_native(kernels):  # the same steps in C++, stopping when stopped
        return native.descend_path(dist, start, n_steps, steps)
    return _descend_path_xla(dist, start, n_steps)


STAY = 26  # descent_steps' code of a cell the descent stays at


def descent_steps(dist, kernels: str = "auto"):
    """uint8[X,Y,Z]: each cell's 26-neighbour step of :func:`descend_path` down ``dist``
    f32[X,Y,Z]: the index into the 26 offsets (itertools.product order) of the neighbour
    minimising dist + step cost (first on ties), when its dist is below the cell's, else
    ``STAY``. A function of the cell alone, so a known map computes it once."""
    if native.use_native(kernels):
        return native.descent_steps(dist)
    return _descent_steps_xla(dist)


def _descent_steps_xla(dist):
    """Pure-JAX :func:`descent_steps` (`_descend_step` at every cell)."""
    dist = jnp.asarray(dist, jnp.float32)
    dpad = jnp.pad(dist, 1, constant_values=INF)
    nx, ny, nz = dist.shape
    dn = jnp.stack([
        dpad[1 + o[0] : 1 + o[0] + nx, 1 + o[1] : 1 + o[1] + ny, 1 + o[2] : 1 + o[2] + nz]
        for o in _OFFS26
    ], -1)  # fmt: skip
    k = jnp.argmin(dn + _COST26, -1)
    best = jnp.take_along_axis(dn, k[..., None], -1)[..., 0]
    return jnp.where(best < dist, k, STAY).astype(jnp.uint8)


def _descend_path_xla(dist, start, n_steps: int):
    """Pure-JAX :func:`descend_path` (the reference of the native kernel)."""
    dist = jnp.asarray(dist, jnp.float32)
    start = jnp.clip(jnp.asarray(start, jnp.int32), 0, jnp.asarray(dist.shape) - 1)
    dpad = jnp.pad(dist, 2, constant_values=INF)
    here = _gather_padded(dpad, start, 2)
    c1 = jnp.where(jnp.isfinite(here), _descend_step(dpad, start), _escape_step(dpad, start))

    def step(c, _):
        n = _descend_step(dpad, c)
        return n, n

    _, rest = lax.scan(step, c1, None, length=n_steps - 1)
    return jnp.concatenate([start[None], c1[None], rest], 0).astype(jnp.int32)


# ----------------------------------------------------------------------------------------------
# Waypoint w1


LOS_CHUNK = 4  # path cells tested for line of sight per step of _first_hidden's loop


def _n_distinct(pathf):
    """Number of distinct cells of a descent path f32[n,3] (its stopped tail repeats one)."""
    return 1 + jnp.sum(jnp.any(pathf[1:] != pathf[:-1], axis=-1))


def _first_hidden(los, pathf):
    """Index of the first path cell (rows of ``pathf`` f32[n,3]) that ``los`` does not see, n if
    it sees them all: the length of the visible prefix.

    A descent path stops for good once it stops (``descend_path``): its first L cells are the
    distinct ones and the rest repeat cell L-1, with the same visibility. So only cells < L are
    tested, ``LOS_CHUNK`` at a time, until one is hidden: typically a chunk or two instead of all
    n (the same answer as testing every cell).
    """
    n = pathf.shape[0]
    n_distinct = _n_distinct(pathf)
    lanes = jnp.arange(LOS_CHUNK)

    def cond(state):
        chunk, first = state
        return (first == n) & (chunk * LOS_CHUNK < n_distinct)

    def body(state):
        chunk, _ = state
        i = chunk * LOS_CHUNK + lanes
        vis = jax.vmap(los)(pathf[jnp.minimum(i, n_distinct - 1)])
        return chunk + 1, jnp.min(jnp.where(~vis & (i < n_distinct), i, n))

    return lax.while_loop(cond, body, (jnp.int32(0), jnp.int32(n)))[1]


def select_w1(
    free,
    dist,
    agent_cell,
    goal_cell,
    n_steps: int,
    n_los_samples: int,
    skip_cells: float = 1.5,
    kernels: str = "auto",
    clearance=None,
    steps=None,
) -> W1Result:
    """Target waypoint w1 for one agent (GO-Flock perception module), in cell coordinates.

    free bool[X,Y,Z], dist f32[X,Y,Z] (e.g. ``wavefront_from_seeds(free, goal_seed(...)).dist``),
    agent_cell, goal_cell f32[3] cell coordinates; n_steps, n_los_samples static ints.

    * goal_visible = goal inside the grid and in line of sight of the agent; then w1 = goal.
    * Otherwise follow :func:`descend_path` from the agent's cell and take the farthest path cell
      such that it and every earlier path cell are in line of sight (the tangent to the inflated
      obstacle, the paper's deviation-minimising choice); at least path[1], the next cell.
    * If the agent's own cell is occupied (inside the inflation), LOS ignores the first
      ``skip_cells`` cells of every segment.
    * If no finite path exists, found = False and w1 = goal (fallback).

    ``clearance`` (optional): :func:`chessboard_clearance` of ``free``; the native line of
    sight then skips samples it proves free (the same result). ``steps`` (optional):
    :func:`descent_steps` of ``dist``, which the native descent looks its steps up in. The
    pure-JAX path ignores both.
    """
    free = jnp.asarray(free, bool)
    dist = jnp.asarray(dist, jnp.float32)
    agent = jnp.asarray(agent_cell, jnp.float32)
    goal = jnp.asarray(goal_cell, jnp.float32)
    shape = jnp.asarray(free.shape, jnp.int32)
    start = jnp.clip(nearest_cell(agent), 0, shape - 1)
    in_obstacle = ~free[start[0], start[1], start[2]]

    def skip_of(target):
        length = jnp.sqrt(jnp.sum((target - agent) ** 2))
        return jnp.where(in_obstacle, skip_cells / jnp.maximum(length, 1e-6), 0.0)

    def los(target):
        return line_of_sight(free, agent, target, n_los_samples, skip_of(target))

    path = descend_path(dist, start, n_steps, kernels, steps)
    pathf = path.astype(jnp.float32)
    if native.use_native(kernels) and n_los_samples >= 2:  # the same samples in C++, cell by cell
        t = jnp.linspace(0.0, 1.0, n_los_samples, dtype=jnp.float32)
        hidden_goal = native.first_hidden(
            free, agent, goal[None], skip_of(goal)[None], t, 1, clearance
        )
        goal_los = hidden_goal == 1
        goal_visible = _inside(free.shape, goal) & goal_los
        # w1 is the goal when it is visible: the path's visibility is then not needed
        n_test = jnp.where(goal_visible, 0, _n_distinct(pathf))
        first = native.first_hidden(
            free, agent, pathf, jax.vmap(skip_of)(pathf), t, n_test, clearance
        )
    else:
        goal_los, first = los(goal), _first_hidden(los, pathf)
        goal_visible = _inside(free.shape, goal) & goal_los
    k = jnp.maximum(first - 1, 1)
    end = path[-1]
    path_found = jnp.isfinite(dist[end[0], end[1], end[2]])
    w1 = jnp.where(goal_visible | ~path_found, goal, pathf[k])
    return W1Result(
        w1_cell=w1.astype(jnp.float32),
        goal_visible=goal_visible,
        path=path,
        found=goal_visible | path_found,
    )
