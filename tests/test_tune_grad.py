"""The pathwise gradient through the soft neighbour selection agrees with finite differences.

The soft |N|-nearest weights σ((d_mid - d_j)/T) have a threshold d_mid that moves with the
distances; its derivative is part of the weights' derivative. Treated as a constant it gave a
spurious feedback that made the pathwise derivative of 10 s pillar flights explode (10^8-10^9,
docs/tuning.md). The references are central finite differences.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import apf, tune, tune_objective
from goflock_jax import world as world_lib
from goflock_jax.params import make_config, make_params
from goflock_jax.physics import broadcast_physics, make_physics
from goflock_jax.types import Percept


def test_soft_neighbour_weights_jacobian_matches_central_differences():
    rng = np.random.default_rng(4)
    pos = jnp.asarray(rng.uniform(-3.0, 3.0, (7, 3)), jnp.float32)
    temperature, k = 0.5, 3

    def weights(p):
        return apf.soft_neighbour_weights(p, jnp.int32(2), k, temperature)

    jac = np.asarray(jax.jit(jax.jacfwd(weights))(pos)).reshape(7, -1)  # [M, M·3]
    h = 1e-2
    steps = h * jnp.eye(pos.size, dtype=jnp.float32).reshape(-1, 7, 3)
    moved = jax.jit(jax.vmap(weights))
    fd = (np.asarray(moved(pos + steps)) - np.asarray(moved(pos - steps))).T / (2 * h)
    assert np.max(np.abs(jac)) > 0.1  # the weights around the threshold do move
    np.testing.assert_allclose(jac, fd, atol=2e-3 * np.max(np.abs(fd)))


def test_flock_velocity_jacobian_with_soft_selection_matches_central_differences():
    # one navigation tick's APF commands of 9 drones (|N| = 3 < M - 1: soft selection), goal
    # in sight, no obstacle sensed: a smooth function of the positions
    m, temperature = 9, 0.25
    cfg = make_config(n_neighbours=3, smooth_temperature=temperature)
    rng = np.random.default_rng(5)
    pos = jnp.asarray(rng.uniform(-4.0, 4.0, (m, 3)) * [1.0, 1.0, 0.3] + [0, 0, 3], jnp.float32)
    goal = jnp.asarray([20.0, 1.0, 3.0], jnp.float32)
    far = jnp.full((m, 3), 1e3, jnp.float32)
    percepts = Percept(w1=jnp.broadcast_to(goal, (m, 3)), w2=far, w3=far, w4=far,
                       goal_visible=jnp.ones(m, bool))  # fmt: skip
    params = make_params()

    def commands(p):
        def one(i):
            view = apf.AgentView(i, p, jnp.zeros_like(p), percepts, jnp.zeros(3, jnp.int32), goal,
                                 cfg=cfg)  # fmt: skip
            return apf.goflock_law(params, view)

        return jax.vmap(one)(jnp.arange(m))

    jac = np.asarray(jax.jit(jax.jacfwd(commands))(pos)).reshape(m * 3, m * 3)
    h = 1e-3
    steps = h * jnp.eye(m * 3, dtype=jnp.float32).reshape(-1, m, 3)
    moved = jax.jit(jax.vmap(commands))
    fd = (np.asarray(moved(pos + steps)) - np.asarray(moved(pos - steps))).reshape(m * 3, -1).T
    fd = fd / (2 * h)
    np.testing.assert_allclose(jac, fd, atol=5e-3 * np.max(np.abs(fd)))


# A 9-drone flock in open space (the one box is more than 4 m from every path), goal in sight:
# the percepts never switch and the obstacle terms are exponentially small, so the 3 s rollout
# at T = 0.05 is smooth in the gains; |N| = 3 < M - 1, so the soft selection is active.
# max_accel is raised so that the point mass's acceleration clip (a kink) never binds.
FLOCK_CFG = make_config(
    grid_cell=1.0, grid_shape=(24, 16, 6), path_steps=16, n_neighbours=3, t_max=3.0,
    collision_response="pass", smooth_temperature=0.05,
)  # fmt: skip
FLOCK_SPACE = tune_objective.GainSpace(("phi_n", "phi_g", "tau", "beta", "phi_max"))


@pytest.mark.slow  # one compile of the 9-drone gradient (~1 min on 2 loaded cores)
def test_pathwise_gradient_of_a_flock_with_soft_selection_matches_central_differences():
    rng = np.random.default_rng(0)
    grid = [[4.0 + 2.2 * (k % 3), -2.2 + 2.2 * (k // 3), 3.0] for k in range(9)]
    starts = np.asarray(grid) + rng.uniform(-0.4, 0.4, (9, 3)) * [1.0, 1.0, 0.5]
    world = world_lib.make_world(
        boxes=[{"center": [1.0, -7.5, 3.0], "size": [1.0, 1.0, 6.0], "yaw": 0.0}],
        bounds=[[0.0, -8.0, 0.0], [24.0, 8.0, 6.0]], starts=starts.tolist(),
        goal=[21.0, 0.5, 3.0], capacity=(1, 1, 1),
    )  # fmt: skip
    base, objective = make_params(), tune_objective.Objective(w_collision=0.0)
    worlds, keys = world_lib.stack_worlds([world]), jax.random.PRNGKey(0)[None]
    maps = tune.precompute_maps(base, FLOCK_CFG, worlds, keys)
    batch = tune_objective.ScenarioSet(
        worlds, keys, maps, broadcast_physics(make_physics(max_accel=1000.0), 1)
    )

    def loss(z):
        params = FLOCK_SPACE.to_params(z, base)
        return tune_objective.batch_objective(
            params, FLOCK_CFG, objective, batch.worlds, batch.keys, batch.maps,
            physics=batch.physics,
        ).total  # fmt: skip

    # forward mode: one compile serves the derivatives and the differences' values
    value_and_slope = jax.jit(lambda z, t: jax.jvp(loss, (z,), (t,)))
    z0 = FLOCK_SPACE.from_params(base)
    eye = jnp.eye(z0.shape[0], dtype=jnp.float32)
    h = 1e-2
    for i, name in enumerate(FLOCK_SPACE.tuned):
        slope = float(value_and_slope(z0, eye[i])[1])
        up = float(value_and_slope(z0 + h * eye[i], eye[i])[0])
        down = float(value_and_slope(z0 - h * eye[i], eye[i])[0])
        fd = (up - down) / (2 * h)
        assert abs(fd) > 1e-3, (name, fd)
        # with the threshold held constant: τ 4.7 % and β 29 % off
        assert abs(slope - fd) <= 0.02 * abs(fd), (name, slope, fd)
