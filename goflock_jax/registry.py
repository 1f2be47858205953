"""The controller registry: every velocity law by its ``Config.controller`` name, and the
per-flock evaluation that looks a law up and vmaps it over the agents.

A law has the signature ``law(params, view: apf.AgentView) -> f32[3]`` (m/s). GO-Flock's
law lives in `apf`, the paper's reference controllers in `controllers`, Vásárhelyi et al.'s
model in `vasarhelyi`; this module imports them and is the only place that maps names to
laws (a new controller adds one entry here and its name to ``params.CONTROLLERS``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from goflock_jax import apf, controllers, vasarhelyi
from goflock_jax.types import Params, Percept

CONTROLLER_FUNCTIONS = {
    "goflock": apf.goflock_law,
    "baseline": controllers.baseline_law,
    "mcguire": controllers.mcguire_law,
    "ablation-1": controllers.ablation1_law,
    "ablation-2": controllers.ablation2_law,
    "ablation-3": controllers.ablation3_law,
    "olfati-saber": controllers.olfati_saber_law,
    "vasarhelyi": vasarhelyi.vasarhelyi_law,
}


def flock_velocities(
    params: Params, controller: str, n_neighbours: int, pos: jax.Array, vel: jax.Array,
    percepts: Percept, goal: jax.Array, cfg=None, physics=None,
) -> jax.Array:  # fmt: skip
    """Velocity commands f32[M,3] for every agent from believed pos/vel: f32[M,3] shared by
    all, or f32[M,M,3] per receiver (row i the flock as agent i sees it, `comm`); cfg (static
    Config) and physics (traced Physics) reach the laws through ``AgentView``."""
    law = CONTROLLER_FUNCTIONS[controller]

    def one(i, pos, vel, nbrs):
        return law(params, apf.AgentView(i, pos, vel, percepts, nbrs, goal, cfg, physics))

    agents = jnp.arange(pos.shape[0])
    if pos.ndim == 3:
        nbrs = jax.vmap(lambda i, p: apf.nearest_neighbours(p, i, n_neighbours))(agents, pos)
        return jax.vmap(one)(agents, pos, vel, nbrs)
    nbrs = apf.flock_neighbours(pos, n_neighbours, "auto" if cfg is None else cfg.kernels)
    return jax.vmap(lambda i, n: one(i, pos, vel, n))(agents, nbrs)
