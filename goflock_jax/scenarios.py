"""Scenario generators of the paper's studies (host-side NumPy, deterministic).

Generators are deterministic: an int seed (or a JAX PRNG key, whose key data is used as the seed
words) feeds ``numpy.random.default_rng([salt, *seed_words])`` with a per-generator salt. Each
generator has a fixed capacity (``SCENARIO_CAPACITY``), so any batch of its worlds stacks without
padding and a sweep compiles once. ``SCENARIO_GRID`` gives a planner grid (0.5 m cells) covering
each generator's bounds from ``geometry.known_grid_origin(world)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import jax
import numpy as np

from goflock_jax import geometry
from goflock_jax import world as world_lib
from goflock_jax.types import World

# --------------------------------------------------------------------------------------------
# Scenario generators (host-side NumPy, deterministic)
# --------------------------------------------------------------------------------------------

TALL_Z = (-50.0, 50.0)  # "infinitely tall" obstacles span this z range
CLUSTER_SPACING = 2.75  # start lattice spacing (m), about tau = 3
CLUSTER_JITTER = 0.25  # uniform jitter of each start (m, per horizontal axis)
CLUSTER_Z_JITTER = 0.2


def _seed_words(seed) -> list[int]:
    if hasattr(seed, "dtype") and jax.dtypes.issubdtype(seed.dtype, jax.dtypes.prng_key):
        seed = jax.random.key_data(seed)
    if world_lib.is_number(seed) or (
        isinstance(seed, np.ndarray | jax.Array) and np.ndim(seed) == 0
    ):
        value = int(seed) if world_lib.is_number(seed) else int(np.asarray(seed))
        if value < 0:
            raise ValueError(f"seed must be a non-negative integer or a JAX PRNG key, got {seed!r}")
        return [value]
    arr = np.asarray(seed)
    if arr.ndim != 1 or arr.dtype.kind not in "ui":
        raise ValueError(f"seed must be a non-negative integer or one JAX PRNG key, got {seed!r}")
    return [int(v) for v in arr.astype(np.uint32)]


def _rng(seed, salt: int) -> np.random.Generator:
    return np.random.default_rng([salt, *_seed_words(seed)])


START_FORMATIONS = ("planar", "cluster3d")


def _cluster(rng, n: int, center, z: float, spacing: float) -> np.ndarray:
    """``n`` starts on a jittered lattice centred at ``center`` (x, y): ceil(sqrt(n)) columns
    across y, rows along x."""
    if not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n_agents must be an integer >= 1, got {n!r}")
    ncol = int(math.ceil(math.sqrt(n)))
    nrow = int(math.ceil(n / ncol))
    idx = np.arange(n)
    row, col = idx // ncol, idx % ncol
    x = center[0] + (row - (nrow - 1) / 2) * spacing
    y = center[1] + (col - (ncol - 1) / 2) * spacing
    jit = rng.uniform(-CLUSTER_JITTER, CLUSTER_JITTER, (n, 2))
    zz = z + rng.uniform(-CLUSTER_Z_JITTER, CLUSTER_Z_JITTER, n)
    return np.stack([x + jit[:, 0], y + jit[:, 1], zz], -1)


def bcc_offsets(n: int, spacing: float) -> np.ndarray:
    """The ``n`` points of a body-centred cubic lattice (nearest-neighbour distance
    ``spacing``) nearest its body centre at the origin, within one cell height (|z| ≤ a/2,
    cube edge a = 2 spacing / √3): f32[n, 3] offsets. For n = 9: the centre and the 8
    corners of a cube of edge a (3.18 m at spacing 2.75), every drone ``spacing`` from the
    centre; vertical extent ±a/2."""
    a = 2.0 * spacing / math.sqrt(3.0)
    k = int(math.ceil(math.sqrt(n))) + 1
    grid = np.arange(-k, k + 1, dtype=np.float64)
    gx, gy = np.meshgrid(grid, grid, indexing="ij")
    centres = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], -1) * a
    corners = [
        np.stack([gx.ravel() + 0.5, gy.ravel() + 0.5, np.full(gx.size, z)], -1) * a
        for z in (-0.5, 0.5)
    ]
    pts = np.concatenate([centres, *corners])
    d = np.round(np.linalg.norm(pts, axis=1), 9)
    order = np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0], d))  # by distance, ties by position
    return pts[order[:n]]


def start_cluster(rng, n: int, center, z: float, spacing: float, formation: str = "planar"):
    """Starts f64[n, 3] of a generated scenario around (center, z).

    "planar": the jittered horizontal lattice of `_cluster` (3 x 3 for 9 drones, the
    default). "cluster3d": `bcc_offsets` (a 3D cluster, the same nearest-neighbour spacing),
    each start jittered as the planar one (±0.25 m horizontally, ±0.2 m vertically).
    """
    if formation == "planar":
        return _cluster(rng, n, center, z, spacing)
    if formation != "cluster3d":
        raise ValueError(f"formation {formation!r}; allowed: {list(START_FORMATIONS)}")
    if not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n_agents must be an integer >= 1, got {n!r}")
    off = bcc_offsets(int(n), spacing)
    jit = rng.uniform(-CLUSTER_JITTER, CLUSTER_JITTER, (n, 2))
    zz = rng.uniform(-CLUSTER_Z_JITTER, CLUSTER_Z_JITTER, n)
    return np.stack([center[0] + off[:, 0] + jit[:, 0], center[1] + off[:, 1] + jit[:, 1],
                     z + off[:, 2] + zz], -1)  # fmt: skip


def cluster_half_height(formation: str, spacing: float = CLUSTER_SPACING) -> float:
    """Largest |z - z_centre| of a formation's starts (m), jitter included."""
    half = spacing / math.sqrt(3.0) if formation == "cluster3d" else 0.0
    return half + CLUSTER_Z_JITTER


def _tall_box(x, y, sx, sy, yaw) -> dict:
    return {
        "center": [x, y, 0.5 * (TALL_Z[0] + TALL_Z[1])],
        "size": [sx, sy, TALL_Z[1] - TALL_Z[0]],
        "yaw": yaw,
    }


def _tall_cylinder(x, y, r) -> dict:
    return {"center": [x, y], "radius": r, "z": list(TALL_Z)}


WALL_BOUNDS = [[0.0, -16.0, 0.0], [40.0, 16.0, 6.0]]
PILLARS_BOUNDS = [[0.0, -16.0, 0.0], [56.0, 16.0, 6.0]]
FOREST_BOUNDS = [[0.0, -16.0, 0.0], [56.0, 16.0, 14.0]]
NOMINAL_ALTITUDE = 3.0  # flight altitude of the infinitely-tall-obstacle scenarios (m)


def _single_obstacle_world(rng, n_agents, spacing, obstacle_fn, formation="planar"):
    """Start cluster ~10 m before an obstacle at x ~ 20, goal ~10 m after it; the straight line
    from the start centroid to the goal crosses the obstacle near its middle."""
    x_obs = 20.0 + rng.uniform(-1.0, 1.0)
    xs = x_obs - 10.0 + rng.uniform(-0.5, 0.5)
    xg = x_obs + 10.0 + rng.uniform(-0.5, 0.5)
    ys, yg = rng.uniform(-2.5, 2.5, 2)
    y_line = ys + (yg - ys) * (x_obs - xs) / (xg - xs)
    obstacle = obstacle_fn(rng, x_obs, y_line)
    z = NOMINAL_ALTITUDE
    starts = start_cluster(rng, n_agents, (xs, ys), z, spacing, formation)
    goal = [xg, yg, z]
    return obstacle, starts, goal


WALL_CAPACITY = (1, 1, 1)


def wall(
    seed, n_agents: int = 9, spacing: float = CLUSTER_SPACING, formation: str = "planar"
) -> World:
    """Experiment 1: one infinitely tall 5 m x 0.5 m wall (5 m across the flight direction,
    yaw in ±0.2 rad, centre within ±1 m of the start→goal line) at x ≈ 20 ± 1, start cluster
    ≈ 10 m before it, goal ≈ 10 m after it, lateral offsets in ±2.5 m. Altitude 3 m.
    ``formation``: the start cluster's shape (`start_cluster`)."""
    rng = _rng(seed, 101)

    def obstacle(rng, x, y_line):
        return _tall_box(x, y_line + rng.uniform(-1.0, 1.0), 0.5, 5.0, rng.uniform(-0.2, 0.2))

    box, starts, goal = _single_obstacle_world(rng, n_agents, spacing, obstacle, formation)
    w = world_lib.make_world(
        boxes=[box], bounds=WALL_BOUNDS, starts=starts, goal=goal, capacity=WALL_CAPACITY
    )
    return world_lib.validate_world(w)


PILLAR_SIDE = 2.5 / math.sqrt(2.0)  # square cuboid of 2.5 m diagonal


def pillar(
    seed, n_agents: int = 6, spacing: float = CLUSTER_SPACING, formation: str = "planar"
) -> World:
    """Ablation: one infinitely tall square cuboid of 2.5 m diagonal (1.77 m side, random yaw),
    centre within ±0.4 m of the start→goal line; layout otherwise as ``wall``."""
    rng = _rng(seed, 202)

    def obstacle(rng, x, y_line):
        return _tall_box(
            x,
            y_line + rng.uniform(-0.4, 0.4),
            PILLAR_SIDE,
            PILLAR_SIDE,
            rng.uniform(0, math.pi / 2),
        )

    box, starts, goal = _single_obstacle_world(rng, n_agents, spacing, obstacle, formation)
    w = world_lib.make_world(
        boxes=[box], bounds=WALL_BOUNDS, starts=starts, goal=goal, capacity=WALL_CAPACITY
    )
    return world_lib.validate_world(w)


PILLARS_CAPACITY = (64, 64, 1)
PILLARS_FIELD_X = (12.0, 42.0)  # depth of the obstacle field (obstacle centres)
PILLARS_FIELD_Y = (-15.0, 15.0)
PILLARS_LATTICE = 5.2  # layout "lattice": centre spacing of the hexagonal lattice (m)
PILLARS_JITTER = 0.5  # layout "lattice": uniform jitter of each centre (m, per axis)
PILLARS_MIN_GAP = 2.5  # layout "random": minimum gap between bounding circles (m)
PILLARS_DARTS = 4000  # layout "random": candidate centres thrown (saturates the field)
PILLAR_DIAGONAL = 2.0
PILLARS_LAYOUTS = ("random", "lattice")


def _add_pillar(rng, cx, cy, boxes: list, cylinders: list) -> None:
    """A 2 m-diagonal obstacle at (cx, cy): a square cuboid (random yaw) or a cylinder, 50/50."""
    if rng.uniform() < 0.5:
        side = PILLAR_DIAGONAL / math.sqrt(2.0)
        boxes.append(_tall_box(cx, cy, side, side, rng.uniform(0.0, math.pi / 2)))
    else:
        cylinders.append(_tall_cylinder(cx, cy, PILLAR_DIAGONAL / 2.0))


def _lattice_pillars(rng, boxes: list, cylinders: list) -> None:
    """Jittered hexagonal lattice (5.2 m spacing, ±0.5 m jitter, random phase)."""
    s = PILLARS_LATTICE
    dx = s * math.sqrt(3.0) / 2.0
    phase = rng.uniform(0.0, 1.0, 2) * np.array([dx, s])
    x = PILLARS_FIELD_X[0] + phase[0] * 0.25
    row = 0
    while x <= PILLARS_FIELD_X[1]:
        y = PILLARS_FIELD_Y[0] + (phase[1] + 0.5 * s * (row % 2)) % s
        while y <= PILLARS_FIELD_Y[1]:
            cx, cy = np.array([x, y]) + rng.uniform(-PILLARS_JITTER, PILLARS_JITTER, 2)
            _add_pillar(rng, cx, cy, boxes, cylinders)
            y += s
        x += dx
        row += 1


def poisson_disk_centres(rng, min_distance: float, n_darts: int, x_range, y_range, cap: int):
    """Random sequential (dart-throwing) Poisson-disk sample: ``n_darts`` uniform candidates
    in the rectangle, each kept when at least ``min_distance`` from every kept one, at most
    ``cap`` kept. f64[n, 2].

    Each kept dart strikes out, in one vectorised pass, every later dart it is too close to;
    the next kept one is the first dart left (the same squared distances as testing each
    dart against the kept set in turn, so the same sample bit for bit)."""
    darts = rng.uniform([x_range[0], y_range[0]], [x_range[1], y_range[1]], (n_darts, 2))
    x, y = darts[:, 0], darts[:, 1]
    allowed = np.ones(n_darts, bool)
    kept, start = [], 0
    while len(kept) < cap and start < n_darts:
        j = start + int(np.argmax(allowed[start:]))
        if not allowed[j]:
            break
        kept.append(j)
        dx, dy = x[j + 1 :] - x[j], y[j + 1 :] - y[j]
        allowed[j + 1 :] &= dx * dx + dy * dy >= min_distance**2
        start = j + 1
    return darts[kept].reshape(-1, 2)


def pillars(
    seed, n_agents: int = 9, spacing: float = CLUSTER_SPACING, formation: str = "planar",
    layout: str = "random",
) -> World:  # fmt: skip
    """Experiment 2: a field of infinitely tall obstacles of 2 m diagonal, half square cuboids
    (1.414 m side, random yaw) and half cylinders (2 m diameter), over x ∈ [12, 42],
    y ∈ [-15, 15]. Start cluster at x ≈ 5.5, goal at x ∈ [47, 52]; lateral offsets in ±6 m;
    altitude 3 m.

    layout "random" (default; the paper's "randomly placed ... ~3 m apart"): centres by
    dart-throwing Poisson-disk sampling (`poisson_disk_centres`, 4000 darts, which saturates
    the field) with bounding circles at least 2.5 m apart (so every edge-to-edge gap is
    >= 2.5 m). We read "~3 m apart" as the gap to the nearest neighbour, the space a drone
    flies through, being about 3 m: measured over seeds 0-99 (docs/results/pillars_gaps.md,
    `python -m goflock_jax.studies.pillars_gaps`), 32-40 obstacles (median 35), exact
    nearest-neighbour edge-to-edge gaps 2.50-5.41 m, median 2.87 m, mean 2.98 m, 89 % in
    2.5-3.5 m. layout "lattice": the jittered hexagonal lattice of earlier versions (5.2 m
    spacing, ±0.5 m jitter, random phase; docs/results/pillars_gaps_lattice.md).
    """
    if layout not in PILLARS_LAYOUTS:
        raise ValueError(f"layout {layout!r}; allowed: {list(PILLARS_LAYOUTS)}")
    rng = _rng(seed, 303)
    boxes, cylinders = [], []
    if layout == "lattice":
        _lattice_pillars(rng, boxes, cylinders)
    else:
        centres = poisson_disk_centres(
            _rng(seed, 304), PILLAR_DIAGONAL + PILLARS_MIN_GAP, PILLARS_DARTS,
            PILLARS_FIELD_X, PILLARS_FIELD_Y, min(PILLARS_CAPACITY[:2]),
        )  # fmt: skip
        for cx, cy in centres:
            _add_pillar(rng, cx, cy, boxes, cylinders)
    z = NOMINAL_ALTITUDE
    starts = start_cluster(rng, n_agents, (5.5, rng.uniform(-6.0, 6.0)), z, spacing, formation)
    goal = [rng.uniform(47.0, 52.0), rng.uniform(-6.0, 6.0), z]
    w = world_lib.make_world(
        boxes=boxes, cylinders=cylinders, bounds=PILLARS_BOUNDS, starts=starts, goal=goal,
        capacity=PILLARS_CAPACITY,
    )  # fmt: skip
    return world_lib.validate_world(w)


FOREST_CAPACITY = (1, 48, 72)
FOREST_AREA_X = (8.0, 48.0)  # 40 m deep ...
FOREST_AREA_Y = (-15.0, 15.0)  # ... by 30 m wide
FOREST_LATTICE = 7.0  # tree centre spacing of the jittered hexagonal lattice (m)
FOREST_JITTER = 0.8
FOREST_MIN_GAP = 1.5  # minimum canopy bounding-circle gap between trees (m)
FOREST_BUSHES = 20
FOREST_ALTITUDE = (3.0, 12.0)
CANOPY_MIN_Z = 4.0  # ellipsoids centred above this are canopies (below: bushes)


def forest(
    seed, layout: int = 0, n_agents: int = 9, spacing: float = CLUSTER_SPACING,
    formation: str = "planar",
) -> World:  # fmt: skip
    """Forest (realistic-environment test). ``layout`` (int >= 0; the paper uses two) fixes the
    trees and bushes, ``seed`` the start cluster and goal.

    Trees on a jittered hexagonal lattice (7 m spacing, ±0.8 m jitter, random phase) over
    x ∈ [8, 48], y ∈ [-15, 15]: trunk cylinder (radius 0.15-0.35 m, from z = -0.5 up to the
    canopy centre), canopy ellipsoid (horizontal radii 1.2-2.5 m, vertical 1.5-3 m, centred
    6-11 m high), canopy bounding circles at least 1.5 m apart. 20 bushes (ellipsoids, radii
    0.5-1.5 m horizontal, 0.5-1.2 m vertical, centre at 0.3 x the vertical radius) away from
    trunks. Ground: a 200 m x 200 m x 1 m box with its top at z = 0. Measured (layouts 0-3):
    28-31 trees, canopy cover 24-26 % of the 30 m x 40 m area (vertical projection), gaps
    between Delaunay-neighbour canopies median ≈ 3.2 m, ≈ 87 % of them in 2.5-5 m, a few
    under 2 m (nearest-neighbour gaps 1.7-4.2 m). Start cluster at x ≈ 4, goal at
    x ∈ [51, 53], lateral offsets in ±8 m, altitudes drawn in [3.2, 11.8] (cluster) and
    [3, 12] (goal).
    """
    if not isinstance(layout, int | np.integer) or layout < 0:
        raise ValueError(f"layout must be an integer >= 0, got {layout!r}")
    lrng = np.random.default_rng([404, int(layout)])
    s = FOREST_LATTICE
    dx = s * math.sqrt(3.0) / 2.0
    phase = lrng.uniform(0.0, 1.0, 2) * np.array([dx, s])
    trees = []  # (x, y, a, b, c, zc, trunk radius)
    x = FOREST_AREA_X[0] + 1.2 + phase[0] * 0.3
    row = 0
    while x <= FOREST_AREA_X[1] - 1.2 and len(trees) < FOREST_CAPACITY[1]:
        y = FOREST_AREA_Y[0] + (phase[1] + 0.5 * s * (row % 2)) % s
        while y <= FOREST_AREA_Y[1] and len(trees) < FOREST_CAPACITY[1]:
            for _ in range(50):
                a, b = lrng.uniform(1.2, 2.5, 2)
                cx, cy = np.array([x, y]) + lrng.uniform(-FOREST_JITTER, FOREST_JITTER, 2)
                cx = float(np.clip(cx, FOREST_AREA_X[0] + a, FOREST_AREA_X[1] - a))
                big = max(a, b)
                if all(
                    math.hypot(cx - t[0], cy - t[1]) - big - max(t[2], t[3]) >= FOREST_MIN_GAP
                    for t in trees
                ):
                    c = lrng.uniform(1.5, 3.0)
                    trees.append(
                        (cx, cy, a, b, c, lrng.uniform(6.0, 11.0), lrng.uniform(0.15, 0.35))
                    )
                    break
            y += s
        x += dx
        row += 1
    bushes = []
    for _ in range(2000):
        if len(bushes) >= FOREST_BUSHES:
            break
        bx = lrng.uniform(FOREST_AREA_X[0] + 1.0, FOREST_AREA_X[1] - 1.0)
        by = lrng.uniform(*FOREST_AREA_Y)
        ba, bb = lrng.uniform(0.5, 1.5, 2)
        bc = lrng.uniform(0.5, 1.2)
        if all(math.hypot(bx - t[0], by - t[1]) > t[6] + max(ba, bb) + 0.5 for t in trees):
            bushes.append((bx, by, ba, bb, bc))
    cylinders = [{"center": [t[0], t[1]], "radius": t[6], "z": [-0.5, t[5]]} for t in trees]
    ellipsoids = [{"center": [t[0], t[1], t[5]], "radii": [t[2], t[3], t[4]]} for t in trees]
    ellipsoids += [
        {"center": [b[0], b[1], 0.3 * b[4]], "radii": [b[2], b[3], b[4]]} for b in bushes
    ]
    ground = {"center": [28.0, 0.0, -0.5], "size": [200.0, 200.0, 1.0], "yaw": 0.0}

    rng = _rng(seed, 405)
    half = cluster_half_height(formation, spacing)  # the start cluster stays in [3, 12] m
    z0 = rng.uniform(FOREST_ALTITUDE[0] + half, FOREST_ALTITUDE[1] - half)
    starts = start_cluster(rng, n_agents, (4.0, rng.uniform(-8.0, 8.0)), z0, spacing, formation)
    goal = [rng.uniform(51.0, 53.0), rng.uniform(-8.0, 8.0), rng.uniform(*FOREST_ALTITUDE)]
    w = world_lib.make_world(
        boxes=[ground], cylinders=cylinders, ellipsoids=ellipsoids, bounds=FOREST_BOUNDS,
        starts=starts, goal=goal, capacity=FOREST_CAPACITY,
    )  # fmt: skip
    return world_lib.validate_world(w)


SCENARIOS: dict[str, Callable[..., World]] = {
    "wall": wall,
    "pillar": pillar,
    "pillars": pillars,
    "forest": forest,
}
SCENARIO_CAPACITY = {
    "wall": WALL_CAPACITY,
    "pillar": WALL_CAPACITY,
    "pillars": PILLARS_CAPACITY,
    "forest": FOREST_CAPACITY,
}
SCENARIO_BOUNDS = {
    "wall": WALL_BOUNDS,
    "pillar": WALL_BOUNDS,
    "pillars": PILLARS_BOUNDS,
    "forest": FOREST_BOUNDS,
}
SCENARIO_GRID = {
    name: geometry.grid_shape_for_bounds(b, 0.5) for name, b in SCENARIO_BOUNDS.items()
}


def scenario_batch(name: str, seeds: Sequence, **kwargs) -> World:
    """``stack_worlds([SCENARIOS[name](s, **kwargs) for s in seeds])`` (fixed capacity)."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; known: {list(SCENARIOS)}")
    return world_lib.stack_worlds([SCENARIOS[name](s, **kwargs) for s in seeds])
