"""The tuning objective: the loss of a trajectory, its batch means, and the unconstrained
coordinates z of the tuned gains (`GainSpace`); `tune_estimators` estimates its gradient and
`tune` runs the methods.

Objective (one scenario, averaged over the T ticks of a fixed horizon; then over scenarios):

    L = w_progress · P + w_obstacle · O + w_interagent · C + w_spacing · S + w_alignment · A

    P  progress: (1/TM) Σ_t Σ_i |x_i(t) - g| / |x_i(0) - g|, the remaining fraction of each
       drone's distance to the goal, integrated over time (a smooth proxy of time to goal: a
       flock that flies straight at constant speed halves it by arriving twice as fast)
    O  obstacle: (1/TM) Σ_t Σ_i relu(d_obs - sd(x_i(t)))² / d_obs², sd the exact signed distance
       to the obstacles (geometry.signed_distance), d_obs = ``Objective.obstacle_margin``
    C  inter-agent: (1/TM) Σ_t Σ_i Σ_{j≠i} relu(d_int - |x_i - x_j|)² / d_int²
    S  spacing band: (1/TM) Σ_t Σ_i relu(|n_i(t) - τ_ref| - b)² / τ_ref², n_i the distance to
       the nearest other drone: zero while every drone keeps its nearest neighbour within
       τ_ref ± b (the paper's τ = 3 m unless set; fixed, so tuning τ cannot move the target)
    A  alignment: (1/T) Σ_t (1 - CS~(t)), CS~ the cosine similarity of each velocity with the
       mean velocity with a 0.1 m/s softening of both norms (so 0/0 at rest is 0, smoothly)

Both margins sit above the 0.30 m collision radius, so the penalty rises before a collision and
its gradient points away from it. All terms are smooth functions of the trajectory; the rollout
is smooth in the gains when ``Config.smooth_temperature`` > 0 (apf.py: logistic dead band and
eq. 5 gate, softplus for max(·,0), soft-min for eq. 3 and the φmax clamp, soft neighbour
weights). Percepts (w1..w4, goal visibility) are ``stop_gradient`` (docs/architecture.md): the
gradient treats the waypoints as given and follows the gains through APF and dynamics. While tuning,
``collision_response`` is "pass" (or "contact" when set; never "stop": a collision would freeze
the flock, a step the gradient cannot see) and the horizon is short (``TuneSettings.t_max``,
20 s: the flock is then mid-way through the pillars), so every scenario runs the same number of
ticks.

Tuned gains and their reparametrisation (unconstrained z ∈ R^n → valid gains, both methods
search in z): φn, φg, φo, τ, σs = exp(z) (positive; Adam's steps are relative changes);
β = τ · sigmoid(z) (0 ≤ β < τ, validate_params' constraint). Not tuned by default: φmax (the
speed limit, the paper's experimental variable: tuning it would just fly faster) and never δ
(the obstacle inflation enters perception only, so it has no gradient). ``--tune`` picks a
subset, φmax included.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp

from goflock_jax import geometry
from goflock_jax.checks import check_params
from goflock_jax.numerics import safe_norm
from goflock_jax.params import Config
from goflock_jax.sim import rollout, rollout_scan
from goflock_jax.types import PARAM_DEFAULTS, Params, Trajectory, World, pytree_dataclass

TUNABLE = ("phi_n", "phi_g", "phi_o", "tau", "sigma_s", "beta", "phi_max")  # never delta


DEFAULT_TUNED = ("phi_n", "phi_g", "phi_o", "tau", "sigma_s", "beta")


_Z_CLIP = 12.0  # |z| cap: exp(±12) spans 6e-6..1.6e5, sigmoid(12) < 1 in float32


@dataclasses.dataclass(frozen=True)
class Objective:
    """Weights and margins of the tuning loss (see the module docstring).

    obstacle_margin  d_obs (m): drone centre to obstacle surface below which O grows
    agent_margin     d_int (m): drone centre to drone centre below which C grows
    tau_ref          τ_ref (m): the spacing the flock should keep (paper: τ = 3 m)
    band             b (m): half width of the free spacing band around τ_ref
    align_eps        softening of the speeds in A (m/s)
    w_collision      penalty per scenario with a collision (an obstacle or another drone's
                     centre within collision_radius of a drone's centre, at any tick): 25, so
                     one collision in a batch of B costs 25/B, more than the whole progress
                     P can gain on it (P ≤ 1 per scenario; tuning gains ~0.1). A step of the
                     exact rollout: zero pathwise gradient; the smoothed estimator sees it.
    """

    w_progress: float = 1.0
    w_obstacle: float = 50.0
    w_interagent: float = 50.0
    w_spacing: float = 1.0
    w_alignment: float = 0.1
    obstacle_margin: float = 0.75
    agent_margin: float = 0.75
    tau_ref: float = PARAM_DEFAULTS["tau"]
    band: float = 1.0
    align_eps: float = 0.1
    w_collision: float = 25.0
    collision_radius: float = 0.30


@pytree_dataclass
class LossTerms:
    """The objective's terms (f32[], or f32[B] per scenario) and their weighted sum."""

    total: jax.Array
    progress: jax.Array
    obstacle: jax.Array
    interagent: jax.Array
    spacing: jax.Array
    alignment: jax.Array
    collision: jax.Array


TERM_NAMES = tuple(f.name for f in dataclasses.fields(LossTerms))


def trajectory_loss(objective: Objective, world: World, traj: Trajectory) -> LossTerms:
    """The objective of one scenario's trajectory (pos/vel f32[T,M,3]); differentiable."""
    ob = objective
    pos, vel = traj.pos, traj.vel
    starts = world.starts.astype(pos.dtype)
    m = pos.shape[-2]
    d0 = jnp.maximum(safe_norm(starts - world.goal), 1e-3)
    progress = jnp.mean(safe_norm(pos - world.goal) / d0)

    # One tick at a time, rematerialised on the backward pass: the per-primitive distances of
    # every tick would otherwise be kept for the backward pass (~28 MB per pillars scenario).
    tick_sd = jax.checkpoint(jax.vmap(lambda p: geometry.signed_distance(world, p)))
    sd = jax.lax.map(tick_sd, pos)
    obstacle = jnp.mean(jnp.maximum(ob.obstacle_margin - sd, 0.0) ** 2) / ob.obstacle_margin**2

    eye = jnp.eye(m, dtype=bool)
    d = safe_norm(pos[..., :, None, :] - pos[..., None, :, :])  # [T,M,M]
    close = jnp.where(eye, 0.0, jnp.maximum(ob.agent_margin - d, 0.0) ** 2)
    interagent = jnp.mean(jnp.sum(close, axis=-1)) / ob.agent_margin**2
    if m > 1:
        nearest = jnp.min(jnp.where(eye, jnp.inf, d), axis=-1)  # [T,M]
        off = jnp.maximum(jnp.abs(nearest - ob.tau_ref) - ob.band, 0.0)
        spacing = jnp.mean(off**2) / ob.tau_ref**2
    else:
        spacing = jnp.zeros((), pos.dtype)

    mean_v = jnp.mean(vel, axis=-2, keepdims=True)
    eps2 = ob.align_eps**2
    cos = jnp.sum(vel * mean_v, -1) / jnp.sqrt(
        (jnp.sum(vel * vel, -1) + eps2) * (jnp.sum(mean_v * mean_v, -1) + eps2)
    )
    alignment = 1.0 - jnp.mean(cos)
    closest = jnp.minimum(jnp.min(traj.min_obstacle), jnp.min(traj.min_interagent))
    collision = jax.lax.stop_gradient((closest < ob.collision_radius).astype(pos.dtype))
    total = (
        ob.w_progress * progress + ob.w_obstacle * obstacle + ob.w_interagent * interagent
        + ob.w_spacing * spacing + ob.w_alignment * alignment + ob.w_collision * collision
    )  # fmt: skip
    return LossTerms(total, progress, obstacle, interagent, spacing, alignment, collision)


def scenario_losses(
    params: Params, cfg: Config, objective: Objective, worlds: World, keys, maps, form="scan",
    physics=None,
) -> LossTerms:  # fmt: skip
    """Per-scenario LossTerms (leaves f32[B]) of a batch: worlds/keys/maps (and physics, leaves
    f32[B], or None for the defaults) stacked on axis 0.

    form "scan": `rollout_scan` (differentiable; smooth when cfg.smooth_temperature > 0);
    "while": `rollout` (forward only, stops when every scenario has ended).
    maps: the batch's `initial_perception` states (see `precompute_maps`), or None.
    """
    if form not in ("scan", "while"):
        raise ValueError(f"form {form!r}; allowed: ['scan', 'while']")
    check_params(params, cfg)
    run = {"scan": rollout_scan, "while": rollout}[form]

    def one(w, k, mp, ph):
        return trajectory_loss(objective, w, run(params, cfg, w, k, mp, physics=ph))

    return jax.vmap(one)(worlds, keys, maps, physics)


def batch_objective(
    params, cfg, objective, worlds, keys, maps, form="scan", physics=None
) -> LossTerms:
    """Mean over the batch of `scenario_losses` (leaves f32[])."""
    terms = scenario_losses(params, cfg, objective, worlds, keys, maps, form, physics)
    return jax.tree_util.tree_map(jnp.mean, terms)


@dataclasses.dataclass(frozen=True)
class GainSpace:
    """Unconstrained coordinates z f32[n] of the tuned gains (order: ``tuned``); the other
    fields come from ``base``. Positive gains are exp(z); β = τ · sigmoid(z), so β < τ."""

    tuned: tuple[str, ...] = DEFAULT_TUNED

    def __post_init__(self):
        check_tuned(self.tuned)

    def to_params(self, z: jax.Array, base: Params) -> Params:
        z = jnp.clip(jnp.asarray(z, jnp.float32), -_Z_CLIP, _Z_CLIP)
        values = {f.name: getattr(base, f.name) for f in dataclasses.fields(Params)}
        for i, name in enumerate(self.tuned):
            if name != "beta":
                values[name] = jnp.exp(z[i])
        if "beta" in self.tuned:
            values["beta"] = values["tau"] * jax.nn.sigmoid(z[self.tuned.index("beta")])
        return Params(**values)

    def from_params(self, params: Params) -> jax.Array:
        """Inverse of `to_params` on its range: a gain of 0 (allowed for φn, φo) maps to
        z = -_Z_CLIP, exp(-12) ≈ 6e-6, the smallest value exp(z) takes here; β/τ outside
        [1e-5, 1 - 1e-5] to the nearest end."""
        out = []
        for name in self.tuned:
            if name == "beta":
                r = float(params.beta) / float(params.tau)
                r = min(max(r, 1e-5), 1.0 - 1e-5)
                out.append(math.log(r / (1.0 - r)))
            else:
                value = float(getattr(params, name))
                out.append(math.log(value) if value > math.exp(-_Z_CLIP) else -_Z_CLIP)
        return jnp.asarray(out, jnp.float32)


def check_tuned(tuned) -> tuple[str, ...]:
    tuned = tuple(tuned)
    if not tuned:
        raise ValueError("--tune: name at least one gain")
    for name in tuned:
        if name == "delta":
            raise ValueError(
                "--tune delta: δ enters perception only (stop-gradient, no effect on APF); "
                f"tunable: {list(TUNABLE)}"
            )
        if name not in TUNABLE:
            raise ValueError(f"--tune {name!r}: unknown gain; tunable: {list(TUNABLE)}")
    if len(set(tuned)) != len(tuned):
        raise ValueError(f"--tune {','.join(tuned)}: a gain is named twice")
    return tuned


@pytree_dataclass
class ScenarioSet:
    """A batch of scenarios with their noise keys, precomputed known maps and physical models
    (axis 0 = B; physics None: the defaults)."""

    worlds: World
    keys: jax.Array
    maps: object
    physics: object = None

    @property
    def size(self) -> int:
        return self.keys.shape[0]

    def take(self, idx) -> ScenarioSet:
        idx = jnp.asarray(idx)
        return jax.tree_util.tree_map(lambda x: x[idx], self)


@partial(jax.jit, static_argnames=("cfg", "objective", "space"))
def objective_and_grad(z, base: Params, batch: ScenarioSet, cfg, objective, space):
    """((total, LossTerms), d total / d z) of the mean objective over a batch (scan form; the
    smooth surrogates are on when cfg.smooth_temperature > 0). One compile per (cfg,
    objective, space, batch shape), shared by every caller."""

    def loss_fn(z):
        params = space.to_params(z, base)
        terms = batch_objective(
            params, cfg, objective, batch.worlds, batch.keys, batch.maps, physics=batch.physics
        )
        return terms.total, terms

    return jax.value_and_grad(loss_fn, has_aux=True)(z)


@partial(jax.jit, static_argnames=("cfg", "objective", "space"))
def population_objective(zs, base: Params, batch: ScenarioSet, cfg, objective, space):
    """LossTerms (leaves f32[P]) of every candidate zs f32[P,n], each the mean over the batch:
    the P × B rollouts in one vmapped call (while-loop form, the known maps shared)."""

    def member(z):
        params = space.to_params(z, base)
        return batch_objective(
            params, cfg, objective, batch.worlds, batch.keys, batch.maps, "while", batch.physics
        )

    return jax.vmap(member)(zs)
