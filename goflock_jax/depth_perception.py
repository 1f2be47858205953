"""Depth perception backend: each drone's own depth camera, voxel map, planner and Percept.

Selected by ``Config.perception = "depth"`` (``goflock run --perception depth``); it has the
``perception.BACKENDS`` interface

    init(params, cfg, world, key) -> DepthMaps
    update(params, cfg, world, state, pos f32[M,3], vel f32[M,3], key)
        -> (DepthMaps, Percept with leaves [M, ...], planner_converged bool[])

and runs once per perception period (``Config.perception_hz``, 5 Hz). ``pos`` / ``vel`` are
the believed ones: the image is rendered from, and fused at, the believed pose (see "Pose
noise" below). Per drone, one update does:

1. **Heading** (``Config.depth.heading``). The camera is level (no pitch, no roll) and looks along
   the yaw ψ kept in the state. ``"velocity"`` (default): the target yaw is the direction of
   the horizontal velocity when it exceeds ``heading_min_speed`` (0.3 m/s), otherwise the
   direction of the drone's previous w1 (at start: the goal). ``"goal"``: always toward the
   goal. The yaw moves by ``heading_gain`` (0.5) of the wrapped yaw error per update (a
   first-order filter with a time constant of ~0.3 s at 5 Hz), so it does not flicker with
   the APF command.
2. **Window**. The map is a ``map_shape`` (default 40 x 40 x 16 at ``grid_cell`` = 0.5 m:
   20 m x 20 m x 8 m) window on the world lattice (origin a multiple of the cell) with the
   drone near its centre. It is moved by whole cells (``occupancy.recenter``: what leaves is
   forgotten, what enters is unknown) only when the drone's cell is more than
   ``recenter_margin`` (4) cells from the centre cell on some axis, which keeps the planner's
   goal seeds unchanged for several updates (see warm start). Planning cost is set by the
   window, never by the world.
3. **Depth image** ``raycast_depth.render_depth`` with ``Config.camera`` (default RealSense
   D435-like: 87° x 58°, 64 x 48, 0.2-10 m, nearest 32 primitives; the level-camera path for
   the point mass). Other drones
   (``drone_visibility``): ``"invisible"`` (the paper's workaround: not drawn), ``"visible"``
   (drawn as spheres of ``drone_radius``, so they enter the map as obstacles and are carved
   out again once seen elsewhere), ``"masked"`` (drawn, then the pixels whose ray meets a
   neighbour's sphere at its known pose are set invalid, ``raycast_depth.mask_drones``; what the
   neighbour hides is lost, as on a real drone). Noise: ``raycast_depth.apply_depth_noise`` with
   the camera's parameters (std = a + b z², dropout), off by default.
4. **Voxel map** (log-odds, ``occupancy`` constants: +0.85 hit, -0.4 miss, clamp [-2, 3.5];
   occupied = log-odds > 0, unknown = free for planning). Hits: every valid pixel's end point
   marks its voxel (scatter, as ``occupancy.integrate_depth``). Free space: *projective*
   carving: a voxel whose centre projects into the image at camera-frame depth x > 0 onto a
   valid pixel of depth z with x < z - cell gets the miss update (the voxblox / KinectFusion
   projective rule: the gather over 25 600 voxels costs ~10x less than sampling 3 072 rays
   at half-cell steps and gives the same free set wherever the pixel footprint is finer than a
   voxel, i.e. at every range of the default camera). Each voxel is updated at most once per
   image, a hit wins over a miss; invalid pixels (+inf: no hit in range, dropout, masked
   drones, nearer than ``near``) carve nothing and mark nothing.
5. **Inflation** (conservative, as the known map): the known map blocks a cell when any point
   of it lies within δ of the exact geometry. Here the geometry is only known to lie inside the
   occupied cubes, so a cell is blocked when its cube is closer than δ to an occupied cube:
   cube-to-cube distance is ``cell * |max(|o| - 1, 0)|`` for a cell offset o, so the
   structuring element is the 3x3x3 cube dilated by the ball of radius δ / cell (strictly
   inside; ``occupancy.inflate`` with a radius shortened by 0.01 cell). At δ = cell = 0.5 m it
   is exactly the 26-neighbourhood (the ball is the cell itself: a ``lax.cond`` skips the disc
   loop). Every point of a free cell keeps at least δ clearance from
   every point of every occupied cube, hence from the seen surface. δ is
   ``stop_gradient(params.delta)``, clamped to ``inflate_max_cells`` (2) cells (static bound of
   the traced radius; 1 m at 0.5 m cells).
6. **Plan**: wavefront (``grid_astar`` slab sweeps) on the inflated window from the goal
   seeds ``grid_astar.goal_seed(shape, goal_cell, free=free)``: the goal cell if the goal is in
   the window, otherwise every free boundary cell with its straight-line distance to the goal.
   **Warm start**: when the window did not move and no cell became blocked since the previous
   plan (only cells were freed or unchanged), the seeds are unchanged or new and every old path
   is still valid, so the previous distance field is an upper bound of the new one; Gauss-Seidel
   sweeps from an achievable upper bound converge to the same unique fixed point, and the
   result is exact (tested against a cold start). Otherwise the sweeps start from +inf.
   Convergence is proved by one 26-neighbour Jacobi relaxation that changes nothing
   (``grid_astar.sweep_to_fixed_point``), so an unchanged map costs no sweep at all. Rounds
   are capped at ``wavefront_rounds``; ``planner_converged`` is False if a cap was hit.
7. **Percept**: w1 by ``grid_astar.select_w1`` (farthest descent-path cell in line of sight),
   w2 and w3/w4 by ``occupancy.nearest_and_segment`` (one pass; over the occupied columns
   only while they are at most a quarter of the window's) on the raw (not inflated) occupied
   cubes, as the known mode uses the exact surfaces.
   **Goal visibility**: the goal is inside the window, within the camera's range ``far`` of the
   drone and the segment to it is free on the inflated map. Unknown cells count as free for
   planning, so line of sight alone would call a goal 30 m away behind unseen trees "visible";
   requiring the range means the drone only claims what its camera could have checked. Beyond
   range the drone follows w1, which in open space lies on the straight line to the goal at the
   window's edge, so nothing is lost. Everything returned is ``stop_gradient``-ed.

Loops over the drones: steps 1 and 3-5 and the planner's inputs are ``vmap``-ed (straight-line
array work that vectorises), the window shift (2) and the percept (7) run one drone after
another (``lax.map``), so each drone's ``lax.cond``s cost only what that drone needs (under
``vmap`` they become selects that run both branches). On the CPU the wavefront sweeps (6),
the path descent, the line-of-sight tests and the 3 x 3 x 3 dilation run as compiled C++
kernels (``goflock_jax.native``: the same numbers bit for bit); the sweep kernel solves each
drone of the batch on its own, with its own rounds. Without the kernels the pure-JAX sweeps go
one drone after another (under ``vmap`` every drone would sweep as many rounds as the
slowest). Either way gives the same numbers.

Pose noise (``Physics.pos_noise_std``) is applied by ``sim`` before the backend sees ``pos``: the
image is rendered from and fused at the same believed pose, so the map stays registered to the
world and the noise enters as a wrong believed position (as in the known mode); the frame-to-frame
smearing of a map fused at noisy poses is not modelled (that would need the true pose too).

Memory (default window 40 x 40 x 16 = 25 600 voxels): per drone, log-odds f32 100 KiB, last
distance field f32 100 KiB, goal seeds f32 100 KiB, last free mask bool 25 KiB, plus 33 bytes
of pose/heading/flags: 325 KiB; per 9-drone scenario 2.9 MiB of state; transients of one
update (depth image, projected voxel indices, inflation, sweeps) are a few times the map per
drone being updated.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax import grid_astar, native
from goflock_jax import occupancy as occ_lib
from goflock_jax import raycast_depth as rd
from goflock_jax.params import Config
from goflock_jax.physics import Physics, default_physics
from goflock_jax.types import Params, Percept, World, pytree_dataclass


@pytree_dataclass
class DepthMaps:
    """State of the depth backend for one scenario (leaves [M, ...], one row per drone).

    log_odds  f32[M,X,Y,Z]  voxel map of the window (occupancy.VoxelGrid convention)
    origin    f32[M,3]      window min corner (a multiple of the cell)
    yaw       f32[M]        camera heading ψ (rad)
    w1        f32[M,3]      last w1 (heading target when slow)
    dist      f32[M,X,Y,Z]  last wavefront distance field (warm start)
    free      bool[M,X,Y,Z] last inflated free mask (warm-start validity)
    planned   bool[M]       dist/free hold a plan of this window
    rounds    int32[M]      sweep rounds of the last plan (diagnostics, benchmarks)
    goal_seed f32[M,X,Y,Z]  the goal's seeds for this window before the free cells mask them
                            (``grid_astar.goal_seed`` without ``free``): they change only when
                            the window moves, so they are computed then, not every update
    """

    log_odds: jax.Array
    origin: jax.Array
    yaw: jax.Array
    w1: jax.Array
    dist: jax.Array
    free: jax.Array
    planned: jax.Array
    rounds: jax.Array
    goal_seed: jax.Array


# ---------------------------------------------------------------------------------------------
# Pieces (one drone each; `update` vmaps them)


def _centre_cell(cfg: Config) -> np.ndarray:
    return np.asarray(cfg.depth.map_shape, np.int32) // 2


def window_origin(cfg: Config, p) -> jax.Array:
    """Lattice-aligned window origin f32[3] putting ``p`` in the centre cell."""
    cell = cfg.planner.grid_cell
    idx = jnp.floor(jnp.asarray(p, jnp.float32) / cell).astype(jnp.int32) - _centre_cell(cfg)
    return idx.astype(jnp.float32) * cell


def window_goal_seed(cfg: Config, world: World, origin) -> jax.Array:
    """The goal's seeds f32[X,Y,Z] of the window at ``origin``, free cells not yet masked."""
    goal_cell = grid_astar.world_to_cell(
        world.goal.astype(jnp.float32), origin, cfg.planner.grid_cell
    )
    return grid_astar.goal_seed(cfg.depth.map_shape, goal_cell)


def _wrap(a):
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


def next_yaw(cfg: Config, yaw, p, v, w1_prev, goal, physics: Physics | None = None) -> jax.Array:
    """Heading rule (module docstring, item 1): new yaw f32[] of one drone (``physics``: its
    heading_gain / heading_min_speed, the defaults when None)."""
    physics = default_physics() if physics is None else physics
    to_goal = goal[:2] - p[:2]
    if cfg.depth.heading == "goal":
        target = jnp.arctan2(to_goal[1], to_goal[0])
    else:
        to_w1 = w1_prev[:2] - p[:2]
        fast = jnp.sum(v[:2] ** 2) > physics.heading_min_speed**2
        d = jnp.where(fast, v[:2], to_w1)
        target = jnp.arctan2(d[1], d[0])
    return _wrap(yaw + physics.heading_gain * _wrap(target - yaw))


def render(
    cfg: Config, world: World, p, rotation, others, others_mask, key, level: bool = False,
    physics: Physics | None = None,
) -> jax.Array:  # fmt: skip
    """Depth image f32[H,W] of one drone (visibility mode, then the camera's noise model);
    ``level`` (static): ``rotation`` is a yaw only (see ``raycast_depth.render_depth``);
    ``physics``: the other drones' radius (the defaults when None)."""
    cam = cfg.camera
    radius = (default_physics() if physics is None else physics).drone_radius
    if cfg.depth.drone_visibility == "invisible":
        depth = rd.render_depth(world, cam, p, rotation, level=level)
    else:
        depth = rd.render_depth(
            world, cam, p, rotation, others=others, other_radius=radius,
            others_mask=others_mask, level=level,
        )  # fmt: skip
        if cfg.depth.drone_visibility == "masked":
            depth = rd.mask_drones(
                depth, cam, p, rotation, others, radius=radius, others_mask=others_mask
            )
    if cam.depth_noise_std0 > 0 or cam.depth_noise_quadratic > 0 or cam.dropout_prob > 0:
        depth = rd.apply_depth_noise(depth, cam, key)
    return depth


def integrate_projective(log_odds, origin, cell: float, depth, camera: rd.Camera, p, rotation):
    """Fuse one z-depth image into a log-odds window (module docstring, item 4).

    log_odds f32[X,Y,Z], origin f32[3]; depth f32[H,W] (+inf invalid), camera pose p f32[3],
    rotation f32[3,3] (camera to world). Returns the new log-odds f32[X,Y,Z].
    """
    shape = log_odds.shape
    n_vox = math.prod(shape)
    h, w = camera.height, camera.width
    p = jnp.asarray(p, jnp.float32)
    valid = jnp.isfinite(depth) & (depth >= camera.near) & (depth <= camera.far)
    # Hits: end points of valid pixels.
    pts, ok = rd.depth_to_points(depth, camera, p, rotation)
    hit_flat = occ_lib._flat_drop_index(
        occ_lib.voxel_index(origin, cell, pts.reshape(-1, 3)), ok.reshape(-1), shape
    )
    hits = jnp.zeros((n_vox,), bool).at[hit_flat].set(True, mode="drop").reshape(shape)
    # Free: project voxel centres (separable per axis, then combined in the camera frame).
    rel = [
        origin[a] + (jnp.arange(shape[a], dtype=jnp.float32) + 0.5) * cell - p[a] for a in range(3)
    ]
    r = rotation  # camera axis k in world = r[:, k]; camera coordinate k = sum_a r[a, k] rel_a

    def cam_coord(k):
        return (
            (r[0, k] * rel[0])[:, None, None]
            + (r[1, k] * rel[1])[None, :, None]
            + (r[2, k] * rel[2])[None, None, :]
        )

    xc, yc, zc = cam_coord(0), cam_coord(1), cam_coord(2)
    front = xc > 1e-3
    xs = jnp.where(front, xc, 1.0)
    col = jnp.floor((-(yc / xs) / camera.tan_half_h + 1.0) * 0.5 * w).astype(jnp.int32)
    row = jnp.floor((-(zc / xs) / camera.tan_half_v + 1.0) * 0.5 * h).astype(jnp.int32)
    inside = front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    zpix = jnp.where(valid, depth, -jnp.inf)[jnp.clip(row, 0, h - 1), jnp.clip(col, 0, w - 1)]
    misses = inside & (xc < zpix - cell)
    delta = jnp.where(hits, occ_lib.L_HIT, jnp.where(misses, occ_lib.L_MISS, 0.0))
    return jnp.clip(log_odds + delta, occ_lib.L_MIN, occ_lib.L_MAX)


def _dilate_cube3(a, kernels: str = "auto"):
    """Dilation of bool[X,Y,Z] by the 3x3x3 cube (separable; outside = False)."""
    if native.use_native(kernels):  # the same ORs in C++ (XLA's byte-wise bool loops are slow)
        return native.dilate_cube3(a)
    return _dilate_cube3_xla(a)


def _dilate_cube3_xla(a):
    for ax in range(3):
        n = a.shape[ax]
        pad = [(0, 0)] * 3
        pad[ax] = (1, 1)
        p = jnp.pad(a, pad)
        a = (
            jax.lax.slice_in_dim(p, 0, n, axis=ax)
            | jax.lax.slice_in_dim(p, 1, n + 1, axis=ax)
            | jax.lax.slice_in_dim(p, 2, n + 2, axis=ax)
        )
    return a


def blocked_cells(occupied, delta, cell: float, max_cells: int, kernels="auto") -> jax.Array:
    """Cells closer than ``delta`` (cube to cube) to an occupied cube (module docstring, 5)."""
    r = jnp.maximum(jnp.asarray(delta, jnp.float32) / cell - 0.01, 0.0)
    ball = occ_lib.inflate(occupied, r, max_radius_cells=max_cells)
    return _dilate_cube3(ball, kernels)


def plan_distance(free, seed, init, max_rounds: int, warm=True, kernels="auto"):
    """Wavefront from ``seed`` f32[X,Y,Z] on ``free``, sweep rounds started from ``init`` (an
    achievable upper bound, e.g. +inf or a valid previous field); ``warm`` bool[]: ``init`` is
    a previous field (else +inf: no convergence test before the first round); returns
    (dist, converged, rounds)."""
    free = free | jnp.isfinite(seed)
    return grid_astar.sweep_to_fixed_point(free, seed, init, max_rounds, warm, kernels)


# ---------------------------------------------------------------------------------------------
# Backend


def init(params: Params, cfg: Config, world: World, key) -> DepthMaps:
    """Empty maps centred on the starts, camera toward the goal."""
    del params, key
    starts = world.starts.astype(jnp.float32)
    m = starts.shape[0]
    shape = (m, *cfg.depth.map_shape)
    to_goal = world.goal[None, :2] - starts[:, :2]
    origin = jax.vmap(lambda p: window_origin(cfg, p))(starts)
    return DepthMaps(
        log_odds=jnp.zeros(shape, jnp.float32),
        origin=origin,
        yaw=jnp.arctan2(to_goal[:, 1], to_goal[:, 0]),
        w1=jnp.broadcast_to(world.goal.astype(jnp.float32), (m, 3)),
        dist=jnp.full(shape, jnp.inf, jnp.float32),
        free=jnp.ones(shape, bool),
        planned=jnp.zeros((m,), bool),
        rounds=jnp.zeros((m,), jnp.int32),
        goal_seed=jax.vmap(lambda o: window_goal_seed(cfg, world, o))(origin),
    )


def move_window(cfg: Config, world: World, log_odds, origin, goal_seed, p):
    """Step 2 (window hysteresis) for one drone: (log_odds, origin, goal_seed, moved bool[]).

    A ``lax.cond``: in a scenario-by-scenario loop (``Config.scenario_loop``) the grid is only
    shifted for the drones whose window moves (at 2 m/s at most every fifth update: the window
    moves after more than ``recenter_margin`` = 4 cells, 2 m)."""
    cell = cfg.planner.grid_cell
    here = jnp.floor((p - origin) / cell).astype(jnp.int32) - _centre_cell(cfg)
    margin = np.minimum(cfg.depth.recenter_margin, _centre_cell(cfg) - 1)
    move = jnp.any(jnp.abs(here) > margin)

    def shift(window):
        log_odds, origin, _ = window
        moved = occ_lib.recenter(
            occ_lib.VoxelGrid(log_odds, origin, cell), origin + here.astype(jnp.float32) * cell
        )
        return moved.log_odds, moved.origin, window_goal_seed(cfg, world, moved.origin)

    window = (log_odds, origin, goal_seed)
    return (*jax.lax.cond(move, shift, lambda window: window, window), move)


def _sense(params, physics, cfg: Config, world: World, state_i, i, p, v, others, key,
           body_rot=None):  # fmt: skip
    """Steps 1, 3 and 4 for drone i, whose window ``move_window`` has already placed: returns
    (log_odds, yaw). With ``body_rot`` f32[3,3] (a rigid-body drone's body → world rotation)
    the camera is fixed to the body, tilt included, instead of following the heading rule."""
    log_odds, origin, yaw, w1_prev = state_i
    goal = world.goal.astype(jnp.float32)
    # 1. heading
    if body_rot is None:
        yaw = next_yaw(cfg, yaw, p, v, w1_prev, goal, physics)
        rotation = rd.yaw_pitch_rotation(yaw)
    else:  # body frame = camera frame: x forward, y left, z up
        rotation = body_rot
        yaw = jnp.arctan2(body_rot[1, 0], body_rot[0, 0])
    # 2. window: moved by update() (move_window)
    # 3. image, 4. map
    others_mask = jnp.arange(others.shape[0]) != i
    depth = render(
        cfg, world, p, rotation, others, others_mask, key, level=body_rot is None, physics=physics
    )
    log_odds = integrate_projective(
        log_odds, origin, cfg.planner.grid_cell, depth, cfg.camera, p, rotation
    )
    return log_odds, yaw


def _plan_inputs(params, cfg: Config, world: World, origin, log_odds, goal_seed, free_prev,
                 dist_prev, planned, moved):  # fmt: skip
    """Step 5 and the planner's inputs for one drone (``moved``: its window moved in this
    update): returns (occupied, free, seed, init, warm)."""
    cell = cfg.planner.grid_cell
    occupied = log_odds > 0.0
    # 5. inflation
    delta = jax.lax.stop_gradient(params.delta)
    free = ~blocked_cells(occupied, delta, cell, cfg.planner.inflate_max_cells, cfg.kernels)
    # 6. = grid_astar.goal_seed(shape, goal_cell, free): a goal in the window seeds its cell
    # even if blocked, boundary seeds only where free
    goal_cell = grid_astar.world_to_cell(world.goal.astype(jnp.float32), origin, cell)
    seed = jnp.where(free | grid_astar._inside(cfg.depth.map_shape, goal_cell), goal_seed, jnp.inf)
    if cfg.planner.warm_start:
        warm = planned & ~moved & ~occ_lib.any_true(free_prev & ~free)
        init_d = jnp.where(warm, dist_prev, jnp.inf)
    else:
        warm, init_d = jnp.bool_(False), jnp.full(cfg.depth.map_shape, jnp.inf, jnp.float32)
    return occupied, free, seed, init_d, warm


def _percept(cfg, world, origin, p, occupied, free, dist):
    """Step 7 for one drone."""
    cell = cfg.planner.grid_cell
    goal = world.goal.astype(jnp.float32)
    goal_cell = grid_astar.world_to_cell(goal, origin, cell)
    agent_cell = grid_astar.world_to_cell(p, origin, cell)
    plan = grid_astar.select_w1(
        free,
        dist,
        agent_cell,
        goal_cell,
        cfg.planner.path_steps,
        grid_astar.los_samples(cfg.depth.map_shape),
        kernels=cfg.kernels,
    )
    in_range = jnp.sum((goal - p) ** 2) <= cfg.camera.far**2
    goal_visible = plan.goal_visible & in_range
    w1 = jnp.where(plan.goal_visible, goal, grid_astar.cell_to_world(plan.w1_cell, origin, cell))
    # Trees fill ~200 of the 1 600 columns of a default window: search those when they are at
    # most a quarter (occupancy.nearest_and_segment; the same answer either way).
    max_columns = cfg.depth.map_shape[0] * cfg.depth.map_shape[1] // 4
    near, seg = occ_lib.nearest_and_segment(
        occupied, origin, cell, p, w1, cfg.planner.segment_samples, max_columns=max_columns,
        kernels=cfg.kernels,
    )  # fmt: skip
    return Percept(w1=w1, w2=near.point, w3=seg.w3, w4=seg.w4, goal_visible=goal_visible)


def update(
    params: Params, cfg: Config, world: World, state: DepthMaps, pos, vel, key, rot=None,
    physics: Physics | None = None,
):  # fmt: skip
    """One perception update of every drone (see the module docstring); rot f32[M,3,3]: the
    body attitudes of rigid-body drones (the camera then follows the body), None for the
    point mass; physics: the heading rule's constants and the drone radius (None: defaults)."""
    physics = default_physics() if physics is None else physics
    m = pos.shape[0]
    pos = jax.lax.stop_gradient(pos.astype(jnp.float32))
    vel = jax.lax.stop_gradient(vel.astype(jnp.float32))
    keys = jax.random.split(key, m)
    log_odds, origin, goal_seed, moved = jax.lax.map(
        lambda x: move_window(cfg, world, *x), (state.log_odds, state.origin, state.goal_seed, pos)
    )
    rows = (log_odds, origin, state.yaw, state.w1)
    # Sensing (steps 1, 3, 4) vmapped over the drones (see the module docstring on the loops).
    xs = (rows, jnp.arange(m), pos, vel, keys)
    if rot is None:
        sensed = jax.vmap(lambda *x: _sense(params, physics, cfg, world, *x[:4], pos, x[4]))(*xs)
    else:
        rot = jax.lax.stop_gradient(rot.astype(jnp.float32))
        sensed = jax.vmap(lambda *x: _sense(params, physics, cfg, world, *x[:4], pos, x[4], x[5]))(
            *xs, rot
        )
    log_odds, yaw = sensed
    plan_in = (origin, log_odds, goal_seed, state.free, state.dist, state.planned, moved)
    occupied, free, seed, init_d, warm = jax.vmap(lambda *x: _plan_inputs(params, cfg, world, *x))(
        *plan_in
    )

    # 6. The native kernel solves each drone on its own (its own rounds) in one batched call;
    # the pure-JAX sweeps go one drone after another (under vmap each would run as many rounds
    # as the slowest).
    def solve(fr, s, i, w):
        return plan_distance(fr, s, i, cfg.planner.wavefront_rounds, w, cfg.kernels)

    if native.use_native(cfg.kernels):
        dist, converged, rounds = jax.vmap(solve)(free, seed, init_d, warm)
    else:
        dist, converged, rounds = jax.lax.map(lambda x: solve(*x), (free, seed, init_d, warm))
    # 7. One drone after another: each drone's lax.conds cost only what that drone needs.
    percepts = jax.lax.map(lambda x: _percept(cfg, world, *x), (origin, pos, occupied, free, dist))
    planned = jnp.ones((m,), bool)
    new_state = DepthMaps(
        log_odds, origin, yaw, percepts.w1, dist, free, planned, rounds, goal_seed
    )
    return jax.lax.stop_gradient((new_state, percepts, jnp.all(converged)))


def depth_images(
    cfg: Config, world: World, state: DepthMaps, pos, key=None, physics: Physics | None = None
) -> jax.Array:
    """The images f32[M,H,W] the drones would take now from ``pos`` with their current yaw
    (inspection and tests; the update renders its own after turning)."""
    m = pos.shape[0]
    key = jax.random.PRNGKey(0) if key is None else key

    def one(i, p, yaw, k):
        rot = rd.yaw_pitch_rotation(yaw)
        return render(cfg, world, p, rot, pos, jnp.arange(m) != i, k, level=True, physics=physics)

    return jax.vmap(one)(jnp.arange(m), pos, state.yaw, jax.random.split(key, m))


def memory_bytes(cfg: Config, n_agents: int) -> dict[str, int]:
    """State bytes of the backend: per drone and per scenario."""
    n = math.prod(cfg.depth.map_shape)
    per_drone = 4 * n + 4 * n + n + 4 * n + 4 * (3 + 1 + 3) + 1 + 4
    return {"per_drone": per_drone, "per_scenario": per_drone * n_agents}
