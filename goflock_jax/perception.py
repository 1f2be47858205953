"""The Perception Module: Percept (w1..w4, goal visibility) for each agent.

Known-map mode ("perfect perception"): the planner grid is rasterised from the exact geometry,
inflated by δ, and the wavefront distance field from the goal is computed once per scenario
(the map does not change). Each perception tick then only descends the field from the agent,
picks w1 as the farthest path point in line of sight, and takes w2/w3/w4 from the exact
geometry.

Gradient policy (docs/architecture.md): every Percept is piecewise constant in position, so it is
wrapped in ``stop_gradient``; gains influence the rollout through APF and dynamics only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from goflock_jax import geometry, grid_astar, native
from goflock_jax.params import Config
from goflock_jax.types import Params, Percept, World, pytree_dataclass


@pytree_dataclass
class KnownMap:
    """Planner state of the known-map mode, for one scenario.

    free       bool[X,Y,Z]  cells free after inflation by δ (goal cell forced free)
    dist       f32[X,Y,Z]   wavefront distance to the goal (cell units; +inf unreachable)
    origin     f32[3]       world position of the grid's corner (cell (0,0,0) spans
                            [origin, origin + cell))
    converged  bool[]       the wavefront reached its fixed point within
                            Config.planner.wavefront_rounds
    clearance  u8[X,Y,Z]    `grid_astar.chessboard_clearance` of free, which the native line
                            of sight walks by
    steps      u8[X,Y,Z]    `grid_astar.descent_steps` of dist, which the native descent
                            looks its steps up in (both None where the kernels are not native)
    """

    free: jax.Array
    dist: jax.Array
    origin: jax.Array
    converged: jax.Array
    clearance: jax.Array | None = None
    steps: jax.Array | None = None


# Rasterise through a per-cell candidate index of the primitives (`geometry.geometry_index`: the
# same occupancy, a few primitives per cell instead of all) where it pays (`geometry.index_pays`);
# False evaluates every padded primitive at every cell (the reference the tests compare to).
# The index is not kept in the KnownMap: the rollout's loops would carry (and under vmap
# select) it every period.
INDEXED_GEOMETRY = True


def build_known_map(params: Params, cfg: Config, world: World) -> KnownMap:
    """Rasterise the world over its bounds, inflate by δ, plan from the goal once."""
    origin = geometry.known_grid_origin(world)
    # Conservative rasterisation: a cell is occupied when any point of it lies within δ of an
    # obstacle (centre distance < δ + half the cell diagonal), as a voxel that a surface touches
    # would be after inflation by δ. Every point of a free cell then keeps at least δ clearance.
    half_diagonal = 0.5 * cfg.planner.grid_cell * 3**0.5
    inflate = jax.lax.stop_gradient(params.delta) + half_diagonal
    index = None
    if INDEXED_GEOMETRY and geometry.index_pays(world.capacity):
        shape = geometry.index_shape(cfg.planner.grid_shape, cfg.planner.grid_cell)
        index = geometry.geometry_index(world, origin, shape)
    occupied = geometry.rasterize(
        world, origin, cfg.planner.grid_cell, cfg.planner.grid_shape, inflate, index, cfg.kernels
    )
    goal_cell = grid_astar.world_to_cell(world.goal, origin, cfg.planner.grid_cell)
    seed = grid_astar.goal_seed(cfg.planner.grid_shape, goal_cell)
    free = ~occupied | (seed == 0)
    result = grid_astar.wavefront_from_seeds(free, seed, cfg.planner.wavefront_rounds, cfg.kernels)
    clearance = steps = None
    if native.use_native(cfg.kernels):  # what the native line of sight and descent run by
        clearance = grid_astar.chessboard_clearance(free, kernels=cfg.kernels)
        steps = grid_astar.descent_steps(result.dist, kernels=cfg.kernels)
    return KnownMap(
        free=free, dist=result.dist, origin=origin, converged=result.converged,
        clearance=clearance, steps=steps,
    )  # fmt: skip


def known_percept(cfg: Config, world: World, known: KnownMap, p_i: jax.Array) -> Percept:
    """Percept of one agent at believed position p_i f32[3], from the known map."""
    cell = cfg.planner.grid_cell
    agent_cell = grid_astar.world_to_cell(p_i, known.origin, cell)
    goal_cell = grid_astar.world_to_cell(world.goal, known.origin, cell)
    plan = grid_astar.select_w1(
        known.free, known.dist, agent_cell, goal_cell, cfg.planner.path_steps,
        grid_astar.los_samples(cfg.planner.grid_shape),
        kernels=cfg.kernels, clearance=known.clearance, steps=known.steps,
    )  # fmt: skip
    w1 = jnp.where(
        plan.goal_visible, world.goal, grid_astar.cell_to_world(plan.w1_cell, known.origin, cell)
    )
    w2, _ = geometry.nearest_obstacle_point(world, p_i)
    w3, w4, _ = geometry.segment_obstacle_closest(
        world, p_i, w1, cfg.planner.segment_samples, kernels=cfg.kernels
    )
    percept = Percept(w1=w1, w2=w2, w3=w3, w4=w4, goal_visible=plan.goal_visible)
    return jax.lax.stop_gradient(percept)


def flock_percepts(cfg: Config, world: World, known: KnownMap, pos: jax.Array) -> Percept:
    """Percepts of all agents (leaves [M, ...]) from believed positions pos f32[M,3]."""
    return jax.vmap(lambda p: known_percept(cfg, world, known, p))(pos)


# Perception backends, selected by Config.perception. Each is a pair
#   init(params, cfg, world, key) -> state
#   update(params, cfg, world, state, pos f32[M,3], vel f32[M,3], key, rot=None, physics=None)
#       -> (state, Percept with leaves [M, ...], planner_converged bool[])
# run once per scenario and once per perception period; pos/vel are the believed ones, rot
# f32[M,3,3] the body attitudes of rigid-body drones (None for the point mass), physics the
# traced physical and sensor model (`goflock_jax.physics.Physics`; None: its defaults).


def _known_init(params: Params, cfg: Config, world: World, key) -> KnownMap:
    del key
    return build_known_map(params, cfg, world)


def _known_update(
    params, cfg: Config, world: World, state: KnownMap, pos, vel, key, rot=None, physics=None
):
    del params, vel, key, rot, physics
    return state, flock_percepts(cfg, world, state, pos), state.converged


BACKENDS = {"known": (_known_init, _known_update)}


def _register_depth():
    # imported here: depth_perception uses this module's siblings, not this module
    from goflock_jax import depth_perception

    BACKENDS["depth"] = (depth_perception.init, depth_perception.update)


_register_depth()


def init_perception(params: Params, cfg: Config, world: World, key: jax.Array):
    return BACKENDS[cfg.perception][0](params, cfg, world, key)


def update_perception(
    params, cfg: Config, world: World, state, pos, vel, key, rot=None, physics=None
):
    return BACKENDS[cfg.perception][1](params, cfg, world, state, pos, vel, key, rot, physics)
