"""Metrics against plain NumPy and analytic answers."""

import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import metrics
from goflock_jax.params import Config
from goflock_jax.types import Trajectory

CFG = Config()


def make_traj(pos, vel, active=None, min_inter=None, min_obs=None):
    t, m, _ = pos.shape
    return Trajectory(
        pos=jnp.asarray(pos, jnp.float32), vel=jnp.asarray(vel, jnp.float32),
        active=jnp.ones(t, bool) if active is None else jnp.asarray(active),
        min_interagent=jnp.full(t, 2.0) if min_inter is None else jnp.asarray(min_inter),
        min_obstacle=jnp.full(t, 2.0) if min_obs is None else jnp.asarray(min_obs),
        w1=jnp.zeros((t, m, 3)), planner_converged=jnp.array(True),
    )  # fmt: skip


def test_dispersion_and_cs_match_numpy():
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(5, 4, 3))
    vel = rng.normal(size=(5, 4, 3))
    c = pos.mean(axis=1, keepdims=True)
    np.testing.assert_allclose(
        metrics.dispersion(jnp.asarray(pos)), np.linalg.norm(pos - c, axis=2).mean(1), rtol=1e-5
    )
    vbar = vel.mean(axis=1, keepdims=True)
    cos = (vel * vbar).sum(2) / (np.linalg.norm(vel, axis=2) * np.linalg.norm(vbar, axis=2))
    cs, ok = metrics.cosine_similarity(jnp.asarray(vel))
    np.testing.assert_allclose(cs, cos.mean(1), rtol=1e-5)
    assert np.all(ok)


def test_cs_at_rest_is_left_out_not_nan():
    cs, ok = metrics.cosine_similarity(jnp.zeros((2, 3, 3)))
    assert not np.any(ok) and np.all(np.isfinite(np.asarray(cs)))


def test_straight_flight_analytic():
    """Four drones fly +x at 1.5 m/s, start 10 m from the goal: AV = 1.5, CS = 1, D constant."""
    dt, m = CFG.dt, 4
    offsets = np.array([[0, 1, 0], [0, -1, 0], [1, 0, 0], [-1, 0, 0]], float)
    starts = offsets.copy()
    t = np.arange(1, 301) * dt
    pos = starts[None] + np.stack([1.5 * t, 0 * t, 0 * t], -1)[:, None]
    vel = np.broadcast_to([1.5, 0, 0], pos.shape)
    goal = np.array([10.0, 0, 0])
    r = metrics.run_metrics(CFG, make_traj(pos, vel), jnp.asarray(starts), jnp.asarray(goal))
    # Arrival when the farthest drone (x offset -1, y=±1 … ) is within 3 m of g.
    dist = np.linalg.norm(pos - goal, axis=2).max(1)
    t_end = int(np.argmax(dist < 3.0)) + 1
    assert bool(r.arrived) and bool(r.success)
    np.testing.assert_allclose(float(r.time_to_goal), t_end * dt, rtol=1e-6)
    np.testing.assert_allclose(float(r.AV), 1.5, rtol=1e-4)
    np.testing.assert_allclose(float(r.CS), 1.0, rtol=1e-6)
    np.testing.assert_allclose(float(r.D), 1.0, rtol=1e-5)
    assert m == 4


def test_collisions_and_inactive_ticks():
    pos = np.zeros((10, 2, 3))
    pos[:, 1, 0] = 5.0
    vel = np.ones_like(pos)
    active = np.arange(10) < 6
    min_obs = np.full(10, 1.0)
    min_obs[8] = 0.1  # after the episode ended: must not count
    r = metrics.run_metrics(
        CFG, make_traj(pos, vel, active, min_obs=min_obs), jnp.asarray(pos[0]),
        jnp.array([100.0, 0, 0]),
    )  # fmt: skip
    assert not bool(r.collision) and not bool(r.arrived)
    np.testing.assert_allclose(float(r.duration), 6 * CFG.dt, rtol=1e-6)
    min_obs[3] = 0.29
    r = metrics.run_metrics(
        CFG, make_traj(pos, vel, active, min_obs=min_obs), jnp.asarray(pos[0]),
        jnp.array([100.0, 0, 0]),
    )  # fmt: skip
    assert bool(r.obstacle_collision) and not bool(r.interagent_collision)
    assert not bool(r.success)


def test_permutation_invariance():
    rng = np.random.default_rng(3)
    pos, vel = rng.normal(size=(30, 5, 3)), rng.normal(size=(30, 5, 3))
    perm = rng.permutation(5)
    goal = jnp.array([0.0, 0, 0])
    a = metrics.run_metrics(CFG, make_traj(pos, vel), jnp.asarray(pos[0]), goal)
    b = metrics.run_metrics(
        CFG, make_traj(pos[:, perm], vel[:, perm]), jnp.asarray(pos[0][perm]), goal
    )
    for name in ("D", "CS", "AV"):
        np.testing.assert_allclose(float(getattr(a, name)), float(getattr(b, name)), rtol=1e-5)


def test_summary_statistics():
    from scipy import stats

    x = [1.0, 2.0, 4.0, 7.0]
    s = metrics.mean_std_ci(x)
    half = stats.t.ppf(0.975, 3) * np.std(x, ddof=1) / 2
    assert s["mean"] == pytest.approx(3.5) and s["std"] == pytest.approx(np.std(x, ddof=1))
    assert s["ci95"] == pytest.approx([3.5 - half, 3.5 + half])
    rows = [
        dict(success=True, collision=False, obstacle_collision=False, interagent_collision=False,
             D=1.0, CS=0.9, AV=1.0, min_interagent=1.0, min_obstacle=1.0, time_to_goal=10.0),
        dict(success=False, collision=True, obstacle_collision=True, interagent_collision=False,
             D=9.0, CS=0.1, AV=0.1, min_interagent=0.5, min_obstacle=0.1,
             time_to_goal=float("inf")),
    ]  # fmt: skip
    summary = metrics.summarise(rows)
    assert summary["success_rate"] == 0.5 and summary["collision_rate"] == 0.5
    assert summary["D"]["mean"] == 1.0 and summary["D"]["n"] == 1  # success only
    assert summary["min_obstacle"]["n"] == 2


def test_summary_all_runs_against_numpy_scipy():
    """all_runs: D, CS, AV over every run (failed ones included), mean / ddof-1 std / Student-t
    CI computed here with NumPy and SciPy; the success-only figures keep the successful runs."""
    from scipy import stats

    rng = np.random.default_rng(5)
    n = 11
    success = rng.uniform(size=n) < 0.6
    cols = {
        "success": success, "collision": ~success, "obstacle_collision": ~success,
        "interagent_collision": np.zeros(n, bool), "arrived": np.ones(n, bool),
        "D": rng.uniform(1, 5, n), "CS": rng.uniform(0.3, 1, n), "AV": rng.uniform(0.2, 2, n),
        "min_interagent": rng.uniform(0.5, 2, n), "min_obstacle": rng.uniform(0, 2, n),
        "time_to_goal": np.where(success, rng.uniform(10, 30, n), np.inf),
    }  # fmt: skip
    s = metrics.summarise(cols)
    assert set(s["all_runs"]) == {"D", "CS", "AV"}
    for name in ("D", "CS", "AV"):
        x = cols[name]
        mean, sd = x.mean(), x.std(ddof=1)
        lo, hi = stats.t.interval(0.95, n - 1, loc=mean, scale=stats.sem(x))
        got = s["all_runs"][name]
        assert got["n"] == n
        assert got["mean"] == pytest.approx(mean) and got["std"] == pytest.approx(sd)
        assert got["ci95"] == pytest.approx([lo, hi])
        assert s[name]["n"] == success.sum()
        assert s[name]["mean"] == pytest.approx(x[success].mean())
    assert s["arrival_rate"] == 1.0 and s["timeout_rate"] == 0.0
    late = dict(cols, arrived=np.arange(n) < 3)
    want = np.mean(~late["arrived"] & ~late["collision"])
    assert metrics.summarise(late)["timeout_rate"] == pytest.approx(want)
    empty = metrics.summarise({})
    assert empty["all_runs"]["D"] == {"mean": None, "std": None, "ci95": [None, None], "n": 0}
