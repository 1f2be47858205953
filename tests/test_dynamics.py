"""Point-mass dynamics against closed-form responses."""

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax.dynamics import point_mass_step


def run(v_cmd, steps, dt=1 / 30, tc=0.3, a_max=1e6, noise=0.0, key=None):
    pos = jnp.zeros((1, 3))
    vel = jnp.zeros((1, 3))
    out = []
    for k in range(steps):
        kk = None if key is None else jax.random.fold_in(key, k)
        pos, vel = point_mass_step(pos, vel, jnp.asarray(v_cmd)[None], dt, tc, a_max, noise, kk)
        out.append((np.asarray(pos[0]), np.asarray(vel[0])))
    return out


def test_first_order_response_matches_geometric_series():
    dt, tc, steps = 1 / 30, 0.3, 60
    out = run([1.0, 0, 0], steps, dt, tc)
    k = np.arange(1, steps + 1)
    v_exact = 1.0 - (1.0 - dt / tc) ** k  # discrete first-order lag
    np.testing.assert_allclose([v[0] for _, v in out], v_exact, rtol=1e-5)
    # Trapezoidal position: sum of the average velocity of each step.
    v_prev = np.concatenate([[0.0], v_exact[:-1]])
    np.testing.assert_allclose(
        [p[0] for p, _ in out], np.cumsum((v_prev + v_exact) / 2 * dt), rtol=1e-5
    )
    # Close to the continuous 1 - exp(-t/T) (within the Euler discretisation error).
    assert abs(out[29][1][0] - (1 - np.exp(-1.0 / tc))) < 0.02


def test_acceleration_limit_gives_a_ramp():
    dt, a_max = 1 / 30, 2.0
    out = run([0, 0, 3.0], 30, dt, tc=0.3, a_max=a_max)
    # While the lag would ask for more than a_max, speed grows by a_max·dt per tick.
    np.testing.assert_allclose([v[2] for _, v in out[:10]], a_max * dt * np.arange(1, 11),
                               rtol=1e-5)  # fmt: skip


def test_velocity_noise_statistics():
    key = jax.random.PRNGKey(0)
    out = run([0.0, 0, 0], 3000, dt=1 / 30, tc=1 / 30, noise=0.3, key=key)
    v = np.array([v for _, v in out])
    # With T_v = dt the velocity equals the noisy command each tick: std 0.3 per axis.
    assert abs(v.std() - 0.3) < 0.02 and abs(v.mean()) < 0.02
