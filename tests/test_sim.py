"""Rollouts: batching equals one-at-a-time, reproducibility, masking, compile once, gradients."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import comm, metrics, sim
from goflock_jax import world as world_lib
from goflock_jax.params import make_config, make_params, with_settings
from goflock_jax.physics import make_physics

# A small world: one tall box between 3 drones and the goal, on a coarse 24×16×6 grid.
BOUNDS = [[0.0, -8.0, 0.0], [24.0, 8.0, 6.0]]
CFG = make_config(grid_shape=(24, 16, 6), grid_cell=1.0, t_max=4.0,
                          n_neighbours=2, path_steps=24)  # fmt: skip


def small_world(dy=0.0, yaw=0.0):
    return world_lib.make_world(
        boxes=[{"center": [12.0, dy, 0.0], "size": [1.0, 4.0, 100.0], "yaw": yaw}],
        bounds=BOUNDS,
        starts=[[3.0, -2.0 + dy, 3.0], [3.0, 1.0, 3.0], [5.5, 0.0, 3.0]],
        goal=[21.0, 0.0, 3.0],
        capacity=(2, 1, 1),
    )


@pytest.fixture(scope="module")
def batch():
    worlds = world_lib.stack_worlds([small_world(0.3), small_world(-0.5, 0.2)])
    keys = jnp.stack([jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
    return worlds, keys


NOISY = make_physics(pos_noise_std=0.2, vel_noise_std=0.1)
SINGLE = jax.jit(sim.rollout, static_argnums=1)  # one compile shared by the tests below


@pytest.fixture(scope="module")
def batched_traj(batch):
    worlds, keys = batch
    return sim.batch_rollout(make_params(), CFG, worlds, keys, physics=NOISY)


def test_batch_equals_one_at_a_time_bitwise(batch, batched_traj):
    worlds, keys = batch
    for i in range(2):
        alone = SINGLE(make_params(), CFG, world_lib.world_at(worlds, i), keys[i], physics=NOISY)
        for name in ("pos", "vel", "active", "min_interagent", "min_obstacle"):
            np.testing.assert_array_equal(
                np.asarray(getattr(batched_traj, name)[i]), np.asarray(getattr(alone, name))
            )


def test_scenario_loops_agree_bitwise(batch, batched_traj):
    worlds, keys = batch
    mapped = sim.batch_rollout(make_params(), with_settings(CFG, scenario_loop="map"),
                               worlds, keys, physics=NOISY)  # fmt: skip
    for name in ("pos", "vel", "active", "min_interagent", "min_obstacle", "w1"):
        np.testing.assert_array_equal(
            np.asarray(getattr(mapped, name)), np.asarray(getattr(batched_traj, name))
        )


def test_same_seed_same_result_and_noise_matters(batch, batched_traj):
    worlds, keys = batch
    again = sim.batch_rollout(make_params(), CFG, worlds, keys, physics=NOISY)
    np.testing.assert_array_equal(np.asarray(again.pos), np.asarray(batched_traj.pos))
    other = sim.batch_rollout(make_params(), CFG, worlds, keys[::-1], physics=NOISY)
    assert not np.array_equal(np.asarray(other.pos), np.asarray(batched_traj.pos))


def test_no_recompile_for_new_gains(batch):
    worlds, keys = batch
    sim.batch_rollout(make_params(), CFG, worlds, keys, physics=NOISY)
    size = sim.batch_rollout._cache_size()
    sim.batch_rollout(make_params(phi_n=3.0, tau=2.5), CFG, worlds, keys, physics=NOISY)
    assert sim.batch_rollout._cache_size() == size


def test_flock_moves_toward_goal_without_nan(batched_traj):
    pos = np.asarray(batched_traj.pos)
    assert np.all(np.isfinite(pos))
    progress = pos[:, -1, :, 0].mean(1) - pos[:, 0, :, 0].mean(1)
    assert np.all(progress > 3.0)  # > 3 m along +x in 4 s at φmax = 2 m/s
    speed = np.linalg.norm(np.asarray(batched_traj.vel), axis=-1)
    assert speed.max() <= 2.0 + 0.1 * 4  # φmax plus the velocity tracking noise


def test_finished_scenarios_are_frozen():
    """An episode that ends (on arrival) stops moving and is inactive afterwards."""
    w = world_lib.make_world(
        bounds=BOUNDS, starts=[[18.0, -1.0, 3.0], [18.0, 1.0, 3.0], [19.0, 0.0, 3.0]],
        goal=[21.0, 0.0, 3.0], capacity=(2, 1, 1),
    )  # fmt: skip
    traj = SINGLE(make_params(), CFG, w, jax.random.PRNGKey(0), physics=NOISY)
    active = np.asarray(traj.active)
    assert active[0] and not active[-1]
    n = int(active.sum())
    pos = np.asarray(traj.pos)
    np.testing.assert_array_equal(pos[n:], np.broadcast_to(pos[n - 1], pos[n:].shape))
    m = metrics.run_metrics(CFG, traj, w.starts, w.goal)
    assert bool(m.arrived) and bool(m.success)
    assert float(m.time_to_goal) == pytest.approx(n * CFG.dt, rel=1e-5)


def test_records_in_blocks_equal_period_by_period_records():
    """`rollout` writes its records a block of periods at a time: a flight that ends inside a
    block, with a period count that is not a multiple of the block, has every period in its
    slot (against `_period` stepped one period at a time here) and the frozen final state,
    inactive, after its end."""
    cfg = comm.resolve(with_settings(CFG, t_max=5.2), NOISY)  # 26 periods, blocks of 6
    n_periods = sim._n_periods(cfg)
    assert n_periods % sim._record_block(n_periods) != 0
    w = world_lib.make_world(
        bounds=BOUNDS, starts=[[17.0, -1.0, 3.0], [17.0, 1.0, 3.0], [18.0, 0.0, 3.0]],
        goal=[21.0, 0.0, 3.0], capacity=(2, 1, 1),
    )  # fmt: skip
    params, key = make_params(), jax.random.PRNGKey(4)
    traj = jax.jit(sim.rollout, static_argnums=1)(params, cfg, w, key, physics=NOISY)
    step = jax.jit(
        lambda c, k: sim._period(params, cfg, w, key, k, c, may_be_done=False, physics=NOISY)
    )
    carry = jax.jit(lambda: sim._initial_carry(params, cfg, w, key, None, NOISY))()
    pos, active = [], []
    for k in range(n_periods):
        if bool(carry.done):
            break
        carry, rec = step(carry, k)
        pos.append(np.asarray(rec.pos))
        active.append(np.asarray(rec.active))
    ran = len(pos) * cfg.perception_period
    assert 0 < len(pos) < n_periods and len(pos) % sim._record_block(n_periods) != 0
    np.testing.assert_allclose(np.asarray(traj.pos[:ran]), np.concatenate(pos), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(traj.active[:ran]), np.concatenate(active))
    assert not np.asarray(traj.active[ran:]).any()
    np.testing.assert_array_equal(
        np.asarray(traj.pos[ran:]),
        np.broadcast_to(np.asarray(traj.pos[ran - 1]), traj.pos[ran:].shape),
    )


def test_scan_form_equals_while_form():
    w = small_world(0.3)
    key = jax.random.PRNGKey(3)
    a = SINGLE(make_params(), CFG, w, key, physics=NOISY)
    b = jax.jit(sim.rollout_scan, static_argnums=1)(make_params(), CFG, w, key, physics=NOISY)
    np.testing.assert_allclose(np.asarray(a.pos), np.asarray(b.pos), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(a.active), np.asarray(b.active))


def test_gradients_wrt_every_gain_finite_and_not_all_zero():
    """Loss: distance of the centroid to the goal plus a dispersion band, after 2 s."""
    cfg = with_settings(CFG, t_max=2.0)
    w = world_lib.make_world(
        boxes=[{"center": [6.0, 0.2, 0.0], "size": [1.0, 3.0, 100.0], "yaw": 0.0}],
        bounds=BOUNDS, starts=[[3.0, -1.5, 3.0], [3.0, 1.0, 3.0], [4.4, 0.0, 3.0]],
        goal=[21.0, 0.0, 3.0], capacity=(1, 1, 1),
    )  # fmt: skip

    def loss(params):
        traj = sim.rollout_scan(params, cfg, w, jax.random.PRNGKey(0))
        final = traj.pos[-1]
        d = metrics.dispersion(traj.pos)
        return jnp.linalg.norm(final.mean(0) - w.goal) + jnp.mean((d - 1.5) ** 2)

    grads = jax.jit(jax.grad(loss))(make_params(beta=0.05))
    values = {k: float(v) for k, v in dataclasses.asdict(grads).items()}
    assert all(np.isfinite(v) for v in values.values()), values
    assert any(abs(values[k]) > 0 for k in ("phi_n", "phi_g", "tau", "phi_max")), values


@pytest.mark.slow
@pytest.mark.parametrize("dynamics", ["quadrotor", "mjx"])
def test_gain_gradients_through_rigid_body_dynamics_match_finite_differences(dynamics):
    """d loss / d (φg, φn, τ) through the quadrotor twin and through MJX, on a smooth case
    (no obstacle within σs, smooth surrogates on), against central differences."""
    cfg = with_settings(CFG, t_max=1.0, dynamics=dynamics, smooth_temperature=0.3)
    w = world_lib.make_world(
        bounds=BOUNDS, starts=[[3.0, -2.0, 3.0], [3.0, 1.0, 3.0], [5.5, 0.0, 3.0]],
        goal=[21.0, 0.0, 3.0], capacity=(1, 1, 1),
    )  # fmt: skip
    names = ("phi_g", "phi_n", "tau")
    base = make_params(phi_max=3.0, beta=0.2)

    def loss(x):
        params = dataclasses.replace(base, **dict(zip(names, x, strict=True)))
        traj = sim.rollout_scan(params, cfg, w, jax.random.PRNGKey(0))
        return jnp.mean(traj.pos[-1, :, 0]) + jnp.mean(metrics.dispersion(traj.pos))

    x0 = jnp.array([2.0, 1.5, 3.0], jnp.float32)
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    value, grad = value_and_grad(x0)
    f = jax.jit(loss)
    assert np.all(np.isfinite(np.asarray(grad))) and np.isfinite(float(value))
    for i, name in enumerate(names):
        eps = 0.02 * float(x0[i])
        e = jnp.zeros(3).at[i].set(eps)
        fd = (float(f(x0 + e)) - float(f(x0 - e))) / (2 * eps)
        assert abs(float(grad[i]) - fd) <= 0.05 * abs(fd) + 1e-3, (name, float(grad[i]), fd)
