"""Input checks of the public entry points (`sim.rollout`, `sim.batch_rollout`,
`sim.rollout_scan`, the study and tuning functions), with the command line's messages.

They run on concrete values, before anything is traced: a value that is a JAX tracer (the
function is being traced under ``jit``, ``vmap`` or ``grad``) is skipped, as its caller was
checked already. Shapes are static, so shape checks always run.
"""

from __future__ import annotations

import jax
import numpy as np

from goflock_jax import geometry
from goflock_jax import world as world_lib
from goflock_jax.params import Config, validate_config, validate_params
from goflock_jax.physics import Physics, physics_field_names, validate_physics
from goflock_jax.types import Params, World


def is_concrete(tree) -> bool:
    """No leaf of ``tree`` is a tracer (the values can be read)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def check_delta(params: Params, cfg: Config) -> None:
    """Depth perception inflates by δ with a static bound of ``inflate_max_cells`` cells: a
    larger δ is an error (it would be clamped)."""
    if cfg.perception != "depth":
        return
    cell = cfg.planner.grid_cell
    limit = cfg.planner.inflate_max_cells * cell
    delta = np.asarray(params.delta, np.float64)
    if np.any(delta > limit + 1e-9):
        raise ValueError(
            f"Params.delta = {delta.tolist()} m is more than Config.planner.inflate_max_cells = "
            f"{cfg.planner.inflate_max_cells} cells of Config.planner.grid_cell = {cell} m "
            f"({limit:g} m), the largest inflation depth perception can apply; raise "
            f"inflate_max_cells to at least {int(np.ceil(np.max(delta) / cell - 1e-9))}"
        )


def check_params(params: Params, cfg: Config | None = None) -> None:
    """`validate_params` (and `check_delta` with a cfg) when ``params`` is concrete."""
    if not is_concrete(params):
        return
    validate_params(params)
    if cfg is not None:
        check_delta(params, cfg)


def check_grid(cfg: Config, world: World, name: str) -> None:
    """The known-map planner grid covers the world's bounds (one unbatched world)."""
    need = geometry.grid_shape_for_bounds(np.asarray(world.bounds), cfg.planner.grid_cell)
    if any(n > g for n, g in zip(need, cfg.planner.grid_shape, strict=True)):
        raise ValueError(
            f"Config.planner.grid_shape = {cfg.planner.grid_shape} at grid_cell = "
            f"{cfg.planner.grid_cell} m does not "
            f"cover world {name} (needs at least {need}); raise grid_shape or grid_cell"
        )


def check_world(cfg: Config, world: World, batched: bool) -> None:
    """Shape of ``world`` (one scenario, or a batch with ``batched``); its values (finite,
    starts and goal inside the bounds and outside every obstacle, the grid covering the
    bounds) when concrete."""
    ndim = np.ndim(world.starts)
    want = 3 if batched else 2
    if ndim != want:
        what = "a batch of worlds (stack_worlds)" if batched else "one world (world_at)"
        raise ValueError(f"World.starts has shape {np.shape(world.starts)}; expected {what}")
    validate_config(cfg, n_agents=np.shape(world.starts)[-2])
    if not is_concrete(world):
        return
    # Starts may touch (a collision at t = 0 is a legal experiment), not overlap obstacles.
    world_lib.validate_world(world, clearance=0.0)
    if cfg.perception == "known":
        worlds = world_lib.unstack_worlds(world) if batched else [world]
        for i, w in enumerate(worlds):
            check_grid(cfg, w, f"[{i}]" if batched else "")


def check_keys(keys, batch: int) -> None:
    """``batch`` stacked PRNG keys, one per world."""
    if np.shape(keys)[:1] != (batch,):
        raise ValueError(f"keys has shape {np.shape(keys)}; expected {batch} keys (one per world)")


def check_physics(physics: Physics, cfg: Config, batch: int | None = None) -> None:
    """Leaves of ``physics`` are scalars or, in a batch of ``batch`` scenarios, f32[batch];
    `validate_physics` (with the rules across Physics and Config) when concrete."""
    for name in physics_field_names():
        shape = np.shape(getattr(physics, name))
        if shape != () and (batch is None or shape != (batch,)):
            allowed = "a scalar" + ("" if batch is None else f" or shape ({batch},)")
            raise ValueError(f"Physics.{name} has shape {shape}; allowed: {allowed}")
    if is_concrete(physics):
        validate_physics(physics, cfg)


def check_rollout(
    params: Params, cfg: Config, world: World, batched=False, batched_params=False, physics=None
):
    """Every check of a rollout entry point (see the module docstring)."""
    check_world(cfg, world, batched)
    if physics is not None:
        check_physics(physics, cfg, np.shape(world.starts)[0] if batched else None)
    if batched_params and is_concrete(params):
        lead = {np.shape(x)[:1] for x in jax.tree_util.tree_leaves(params)}
        if lead != {np.shape(world.starts)[:1]}:
            raise ValueError(
                f"batched_params: every Params leaf needs the batch's leading axis "
                f"{np.shape(world.starts)[0]}, got {sorted(lead)}"
            )
    check_params(params, cfg)
