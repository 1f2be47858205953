"""Flocking metrics of the paper (D(t), CS(t), AV) and safety metrics, from a Trajectory.

Definitions (paper, Simulation Setup and Evaluation Metrics):
- D(t) = (1/M) Σ_i |x_i(t) - c(t)|, c(t) the centroid.
- CS(t) = (1/M) Σ_i v_i·v̄ / (|v_i| |v̄|), v̄ the mean velocity. Agents at rest (|v_i| < 1e-3
  m/s) have no heading and are left out of the mean; a tick where v̄ ≈ 0 or every agent is at
  rest has no CS and is left out of the time average.
- AV = |c(0) - c(T)| / T, T the time at which every agent is within 3 m (``goal_radius``) of g
  (the paper's "at least 3 m" reads as "within": the flight ends on arrival). A run that never
  arrives uses its last active tick for T.
- Per-run D and CS are averaged over the ticks from the start to T.
- collision: an obstacle within ``collision_radius`` (0.30 m) of a drone's centre, or two
  drones' centres closer than that, at any tick of the episode.
- success: arrived and no collision. time_to_goal = T for successful runs.
- summaries (`summarise`): D, CS, AV over the successful runs, and over every run
  (``all_runs``, the paper's Table 2 averages every run).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from goflock_jax.numerics import safe_norm
from goflock_jax.params import Config
from goflock_jax.types import Trajectory, pytree_dataclass

_REST_SPEED = 1e-3


def dispersion(pos: jax.Array) -> jax.Array:
    """D(t) for positions f32[..., M, 3] → f32[...] (m)."""
    centroid = jnp.mean(pos, axis=-2, keepdims=True)
    return jnp.mean(safe_norm(pos - centroid), axis=-1)


def cosine_similarity(vel: jax.Array) -> tuple[jax.Array, jax.Array]:
    """CS(t) for velocities f32[..., M, 3] → (cs f32[...], defined bool[...])."""
    mean_v = jnp.mean(vel, axis=-2, keepdims=True)
    speed = safe_norm(vel)
    mean_speed = safe_norm(mean_v)
    moving = speed > _REST_SPEED
    cos = jnp.sum(vel * mean_v, axis=-1) / jnp.maximum(speed * mean_speed, 1e-12)
    n_moving = jnp.sum(moving, axis=-1)
    defined = (n_moving > 0) & (mean_speed[..., 0] > _REST_SPEED)
    cs = jnp.sum(jnp.where(moving, cos, 0.0), axis=-1) / jnp.maximum(n_moving, 1)
    return jnp.where(defined, cs, 0.0), defined


@pytree_dataclass
class RunMetrics:
    """Per-run metrics (leaves f32[] / bool[]; leading batch axis when batched)."""

    D: jax.Array
    CS: jax.Array
    AV: jax.Array
    min_interagent: jax.Array
    min_obstacle: jax.Array
    time_to_goal: jax.Array
    arrived: jax.Array
    obstacle_collision: jax.Array
    interagent_collision: jax.Array
    collision: jax.Array
    success: jax.Array
    duration: jax.Array


def run_metrics(cfg: Config, traj: Trajectory, starts: jax.Array, goal: jax.Array) -> RunMetrics:
    """Metrics of one run. traj: Trajectory of one scenario; starts f32[M,3]; goal f32[3]."""
    dt = cfg.dt
    active = traj.active
    n_active = jnp.sum(active)
    at_goal = jnp.all(safe_norm(traj.pos - goal) < cfg.goal_radius, axis=-1) & active
    arrived = jnp.any(at_goal)
    # T: the arrival tick, else the last active tick (both inclusive, 1-based tick count).
    t_end = jnp.where(arrived, jnp.argmax(at_goal) + 1, n_active)
    window = jnp.arange(active.shape[0]) < t_end
    d_t = dispersion(traj.pos)
    cs_t, cs_defined = cosine_similarity(traj.vel)
    n_window = jnp.maximum(jnp.sum(window), 1)
    cs_mask = window & cs_defined
    centroid_end = jnp.mean(traj.pos[jnp.maximum(t_end - 1, 0)], axis=0)
    duration = t_end * dt
    av = safe_norm(centroid_end - jnp.mean(starts, axis=0)) / jnp.maximum(duration, dt)
    min_inter = jnp.min(jnp.where(active, traj.min_interagent, jnp.inf))
    min_obs = jnp.min(jnp.where(active, traj.min_obstacle, jnp.inf))
    obstacle_collision = min_obs < cfg.collision_radius
    interagent_collision = min_inter < cfg.collision_radius
    collision = obstacle_collision | interagent_collision
    return RunMetrics(
        D=jnp.sum(jnp.where(window, d_t, 0.0)) / n_window,
        CS=jnp.sum(jnp.where(cs_mask, cs_t, 0.0)) / jnp.maximum(jnp.sum(cs_mask), 1),
        AV=av,
        min_interagent=min_inter,
        min_obstacle=min_obs,
        time_to_goal=jnp.where(arrived, duration, jnp.inf),
        arrived=arrived,
        obstacle_collision=obstacle_collision,
        interagent_collision=interagent_collision,
        collision=collision,
        success=arrived & ~collision,
        duration=duration,
    )


def batch_run_metrics(cfg: Config, traj: Trajectory, starts: jax.Array, goal: jax.Array):
    """`run_metrics` over a leading batch axis."""
    return jax.vmap(lambda t, s, g: run_metrics(cfg, t, s, g))(traj, starts, goal)


def time_series(cfg: Config, traj: Trajectory) -> dict[str, np.ndarray]:
    """D(t) and CS(t) of one run over its active ticks, for figures: time (s), D, CS."""
    n = int(np.sum(np.asarray(traj.active)))
    d = np.asarray(dispersion(traj.pos))[:n]
    cs, defined = (np.asarray(a)[:n] for a in cosine_similarity(traj.vel))
    return {"t": (np.arange(n) + 1) * cfg.dt, "D": d, "CS": np.where(defined, cs, np.nan)}


SUMMARY_METRICS = ("D", "CS", "AV", "min_interagent", "min_obstacle", "time_to_goal")
# D, CS, AV and time to goal describe a flight that reached the goal: summarised over the
# successful runs. Safety distances are summarised over every run. The paper's Experiments 1
# and 2 have no notion of success and average every run: D, CS and AV over all runs are given
# as well (``all_runs``; a run that never arrives is measured up to its last tick).
SUCCESS_ONLY = {"D", "CS", "AV", "time_to_goal"}
ALL_RUNS_METRICS = ("D", "CS", "AV")


def mean_std_ci(values) -> dict:
    """Mean, sample std and Student-t 95 % confidence interval [lo, hi] of finite values."""
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return {"mean": None, "std": None, "ci95": [None, None], "n": 0}
    mean = float(np.mean(x))
    if n == 1:
        return {"mean": mean, "std": 0.0, "ci95": [mean, mean], "n": 1}
    std = float(np.std(x, ddof=1))
    half = float(stats.t.ppf(0.975, n - 1) * std / np.sqrt(n))
    return {"mean": mean, "std": std, "ci95": [mean - half, mean + half], "n": n}


def summarise(rows) -> dict:
    """Across-run summary. rows: a list of per-run dicts, or a dict of columns (field → array),
    with the RunMetrics fields as plain numbers."""
    if isinstance(rows, dict):
        cols = {k: np.asarray(v) for k, v in rows.items()}
    else:
        cols = {k: np.array([r[k] for r in rows]) for k in (rows[0] if rows else {})}
    n = len(next(iter(cols.values()))) if cols else 0

    def rate(field):
        return float(np.mean(cols[field].astype(bool))) if n else None

    out = {"n_runs": n, "success_rate": rate("success"), "collision_rate": rate("collision")}
    out["obstacle_collision_rate"] = rate("obstacle_collision")
    out["interagent_collision_rate"] = rate("interagent_collision")
    if n and "arrived" in cols:
        out["arrival_rate"] = rate("arrived")
        # neither arrived nor collided: stuck until the time limit
        out["timeout_rate"] = float(np.mean(~cols["arrived"].astype(bool) & ~cols["collision"]
                                            .astype(bool)))  # fmt: skip
    success = cols["success"].astype(bool) if n else np.zeros(0, bool)
    for name in SUMMARY_METRICS:
        values = cols[name].astype(np.float64) if n else np.zeros(0)
        out[name] = mean_std_ci(values[success] if name in SUCCESS_ONLY else values)
    out["all_runs"] = {
        name: mean_std_ci(cols[name].astype(np.float64) if n else np.zeros(0))
        for name in ALL_RUNS_METRICS
    }
    return out
