"""A batch equals its scenarios run one at a time, bit for bit, on realistic flights: pillar
scenarios with 9 drones and pose and velocity noise, under each loop form over scenarios.

The reference is each scenario's own ``jax.jit(sim.rollout)``. XLA's default CPU code fails
this from a batch width of 4 once the drones near the pillars (every one of the 36 flights
differs by 6 s; none by 3 s: docs/known.md, "Batch identity"); conftest's
``goflock_jax.use_all_cores`` sets ``goflock_jax.BATCH_IDENTITY_FLAGS``, as the ``goflock``
command does.
"""

import dataclasses
import os

import jax
import numpy as np
import pytest

import goflock_jax
from goflock_jax import scenarios, sim
from goflock_jax import world as world_lib
from goflock_jax.params import make_config, make_params, with_settings
from goflock_jax.physics import make_physics

# 36 scenarios: "vmap" is one batch of 36, "groups" two groups of sim.CPU_KNOWN_GROUP = 16
# (lax.map) and the remaining 4 (one vmap).
BATCH = 36
CFG = make_config({"t_max": 6.0, "planner.grid_shape": scenarios.SCENARIO_GRID["pillars"]})
NOISY = make_physics(pos_noise_std=0.2, vel_noise_std=0.1)


@pytest.fixture(scope="module")
def flights():
    """(worlds, keys, each scenario's Trajectory alone)."""
    # Trimmed to the slots in use as batch_rollout trims them, so that a scenario alone flies
    # the same padded world (with the interleaving flag instead of the FMA one, the generator's
    # capacities rounded a segment query's w3 differently in its last bit: docs/known.md,
    # "Batch identity").
    worlds = world_lib.fit_capacity(scenarios.scenario_batch("pillars", list(range(BATCH))))
    keys = jax.random.split(jax.random.PRNGKey(7), BATCH)
    alone = jax.jit(sim.rollout, static_argnums=1)
    singles = [
        alone(make_params(), CFG, world_lib.world_at(worlds, i), keys[i], physics=NOISY)
        for i in range(BATCH)
    ]
    return worlds, keys, singles


@pytest.mark.slow  # three compiles of the pillar pipeline (~15 s each on a quiet core)
@pytest.mark.parametrize("loop", ["vmap", "groups"])
def test_batch_equals_its_scenarios_alone_bitwise(flights, loop):
    worlds, keys, singles = flights
    cfg = with_settings(CFG, scenario_loop=loop)
    batch = sim.batch_rollout(make_params(), cfg, worlds, keys, physics=NOISY)
    assert np.asarray(batch.active)[:, 0].all()  # every flight ran
    names = [f.name for f in dataclasses.fields(batch)]
    for i, one in enumerate(singles):
        for name in names:
            np.testing.assert_array_equal(
                np.asarray(getattr(batch, name)[i]), np.asarray(getattr(one, name)),
                err_msg=f"scenario {i}, {name}, loop {loop}",
            )  # fmt: skip


def test_this_process_runs_with_the_flags():
    """conftest's use_all_cores set every flag before JAX started (the test above relies on it)."""
    flags = os.environ.get("XLA_FLAGS", "")
    assert all(f in flags for f in goflock_jax.BATCH_IDENTITY_FLAGS), flags
