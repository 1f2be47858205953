"""Gradient estimators of the batch-mean tuning objective (`tune_objective`) with respect to
the `GainSpace` coordinates z: randomized smoothing (zeroth order), autodiff through
``rollout_scan`` (jax.checkpoint per perception period), plain, per-scenario clipped, trimmed or
truncated, or the hybrid of trimmed autodiff and central differences for the gains that act
through percept switches (`Estimator` lists them; the default is the one bench/grad.py
measures best). ``bench/grad.py`` measures
them against central differences; the tuner's grad method uses ``TuneSettings.estimator``.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp

from goflock_jax.params import Config
from goflock_jax.sim import rollout_scan
from goflock_jax.tune_objective import (
    GainSpace,
    LossTerms,
    Objective,
    ScenarioSet,
    population_objective,
    trajectory_loss,
)
from goflock_jax.types import Params, replace

ESTIMATORS = ("hybrid", "smoothed", "pathwise", "clipped", "trimmed", "truncated", "mixed")

# Gains whose effect is mostly through percept switches (eq. 5's gate |p_{i-w2}| < σs, eq. 2's
# dead band ||p_{i-j}| - τ| ≤ β): their pathwise derivative misses the switches.
SWITCH_GAINS = ("sigma_s", "beta")

# bench/grad.py's σ of the smoothed variants named "smoothed-orth-R" (other σ: "-sigmaS" added)
BENCH_SIGMA = 0.1


@dataclasses.dataclass(frozen=True)
class Estimator:
    """How the gradient method estimates d L / d z (z: `GainSpace` coordinates).

    hybrid     per coordinate: the trimmed pathwise gradient, except for the ``fd_gains``
               (default σs, β) that are tuned: central differences (L(z + h e_i) − L(z − h
               e_i)) / 2h at h = ``fd_step``, on the same scenarios and noise keys (common
               random numbers). Cost: one pathwise call + 2 forward batches per fd gain
    smoothed   zeroth order: the gradient of L smoothed over a ball of radius σ√n in z
               (per-coordinate spread ≈ σ), unbiased: Σ_j u_j (L(z + σu_j) − L(z − σu_j)) /
               (2σ · directions), u_j = √n × the rows of ``directions`` random orthogonal
               matrices (antithetic pairs; every perturbation on the same scenarios and
               noise keys: common random numbers). Exact for a linear L. Cost: 2n·directions
               + 1 forward batches (the +1 is L(z) itself, for the log).
    pathwise   autodiff through the rollout (``rollout_scan``, checkpointed): ~1.3 forwards
    clipped    pathwise, each scenario's gradient clipped to the batch's median norm
    trimmed    pathwise, per coordinate the mean of the scenarios' gradients without the
               ``trim`` fraction at each end
    truncated  pathwise through the last ``truncate_s`` seconds only (earlier periods see
               the gains as constants)
    mixed      pathwise where it has the sign of the smoothed estimate and is within a
               factor 2 of it, else the smoothed estimate (costs both)
    """

    # the best of bench/grad.py (docs/tuned/grad.json: smoothed-orth-1-sigma0.05)
    name: str = "smoothed"
    sigma: float = 0.05
    directions: int = 1
    trim: float = 0.125
    truncate_s: float = 5.0
    fd_step: float = 0.05
    fd_gains: tuple[str, ...] = SWITCH_GAINS

    def __post_init__(self):
        if self.name not in ESTIMATORS:
            raise ValueError(f"--estimator {self.name!r}; allowed: {list(ESTIMATORS)}")
        if not (math.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"--smooth-sigma {self.sigma!r} must be a finite number in (0, inf)")
        if not (isinstance(self.directions, int) and self.directions >= 1):
            raise ValueError(f"--directions {self.directions!r} must be an integer in [1, inf)")
        if not 0 <= self.trim < 0.5:
            raise ValueError(f"Estimator.trim {self.trim!r} must be in [0, 0.5)")
        if not (math.isfinite(self.truncate_s) and self.truncate_s > 0):
            raise ValueError(f"Estimator.truncate_s {self.truncate_s!r} must be in (0, inf)")
        if not (math.isfinite(self.fd_step) and self.fd_step > 0):
            raise ValueError(f"--fd-step {self.fd_step!r} must be a finite number in (0, inf)")

    @property
    def bench_name(self) -> str:
        """This estimator's variant name in bench/grad.py's results."""
        if self.name != "smoothed":
            return self.name
        sigma = "" if self.sigma == BENCH_SIGMA else f"-sigma{self.sigma:g}"
        return f"smoothed-orth-{self.directions}{sigma}"

    @property
    def pathwise(self) -> bool:
        return self.name != "smoothed"

    @property
    def zeroth_order(self) -> bool:
        return self.name in ("smoothed", "mixed")


def smoothing_directions(key, n: int, directions: int) -> jax.Array:
    """f32[directions·n, n]: rows of `directions` random orthogonal matrices, scaled by √n
    (so E[u uᵀ] = I, and Σ over one matrix of u uᵀ g / n = g exactly)."""
    mats = []
    for k in jax.random.split(key, directions):
        q, r = jnp.linalg.qr(jax.random.normal(k, (n, n)))
        mats.append(q * jnp.sign(jnp.diag(r))[None, :])  # Haar: fix the QR sign convention
    return jnp.concatenate([m.T for m in mats]) * math.sqrt(n)


def smoothed_from_losses(u, up, down, sigma: float) -> jax.Array:
    """The smoothed estimate from the losses L(z ± σu_j) (f32[J] each) of directions u."""
    return jnp.mean(u * ((up - down) / (2.0 * sigma))[:, None], axis=0)


def truncated_rollout_scan(
    params, cfg, world, key, perception_state, truncate_s: float, physics=None
):
    """`sim.rollout_scan` whose gradient flows through the last ``truncate_s`` seconds only:
    the periods before see stop_gradient(params), so the state entering the last periods is a
    constant of the gains (truncated backpropagation). Forward values equal rollout_scan's."""
    from goflock_jax import sim

    n_periods = sim._n_periods(cfg)
    first = n_periods - max(1, round(truncate_s * cfg.perception_hz))
    frozen = jax.lax.stop_gradient(params)
    carry0 = sim._initial_carry(params, cfg, world, key, perception_state, physics)
    pstate = carry0.perception

    @jax.checkpoint
    def body(carry, k):
        live = k >= first
        p = jax.tree_util.tree_map(lambda a, b: jnp.where(live, a, b), params, frozen)
        carry = replace(carry, perception=pstate)
        carry, record = sim._period(p, cfg, world, key, k, carry, physics=physics)
        return replace(carry, perception=None), record

    carry0 = replace(carry0, perception=None)
    final, records = jax.lax.scan(body, carry0, jnp.arange(n_periods))
    return sim._trajectory(records, final.converged)


@partial(jax.jit, static_argnames=("cfg", "objective", "space", "truncate_s"))
def per_scenario_grads(z, base: Params, batch: ScenarioSet, cfg, objective, space,
                       truncate_s: float | None = None):  # fmt: skip
    """(LossTerms f32[B], d total_b / d z f32[B,n]): each scenario's pathwise gradient (their
    mean is the pathwise gradient of the batch mean); truncated when truncate_s is given."""

    def one(w, k, mp, ph):
        def loss(z):
            params = space.to_params(z, base)
            if truncate_s is None:
                traj = rollout_scan(params, cfg, w, k, mp, physics=ph)
            else:
                traj = truncated_rollout_scan(params, cfg, w, k, mp, truncate_s, physics=ph)
            terms = trajectory_loss(objective, w, traj)
            return terms.total, terms

        (_, terms), g = jax.value_and_grad(loss, has_aux=True)(z)
        return terms, g

    return jax.vmap(one)(batch.worlds, batch.keys, batch.maps, batch.physics)


def fd_indices(est: Estimator, space: GainSpace) -> list[int]:
    """Coordinates of z that the hybrid estimator takes by central differences."""
    if est.name != "hybrid":
        return []
    return [i for i, g in enumerate(space.tuned) if g in est.fd_gains]


def central_differences(z, idx, step: float, base, batch, cfg, objective, space):
    """(L(z + h e_i) − L(z − h e_i)) / 2h for i in idx, f32[len(idx)]: the 2·len(idx)
    candidates on the same batch (common random numbers) in one `population_objective` call."""
    eye = jnp.eye(z.shape[0], dtype=z.dtype)[jnp.asarray(idx)]
    zs = jnp.concatenate([z + step * eye, z - step * eye])
    total = population_objective(zs, base, batch, cfg, objective, space).total
    k = len(idx)
    return (total[:k] - total[k:]) / (2.0 * step)


def combine_pathwise(grads: jax.Array, name: str, trim: float = 0.125) -> jax.Array:
    """Batch gradient f32[n] from per-scenario gradients f32[B,n]: plain mean (pathwise,
    truncated), mean after clipping each to the median norm (clipped), trimmed mean (trimmed,
    hybrid)."""
    if name in ("pathwise", "truncated", "mixed"):
        return jnp.mean(grads, axis=0)
    if name == "clipped":
        norms = jnp.linalg.norm(grads, axis=1)
        cap = jnp.median(norms)
        scale = jnp.minimum(1.0, cap / jnp.maximum(norms, 1e-30))
        return jnp.mean(grads * scale[:, None], axis=0)
    if name in ("trimmed", "hybrid"):
        b = grads.shape[0]
        cut = int(math.floor(trim * b))
        srt = jnp.sort(grads, axis=0)
        return jnp.mean(srt[cut : b - cut], axis=0)
    raise ValueError(f"combine_pathwise: {name!r} is not a pathwise estimator")


def mix(pathwise: jax.Array, smoothed: jax.Array) -> jax.Array:
    """Per coordinate: pathwise where it agrees in sign with the smoothed estimate and is
    within a factor 2 of it, else the smoothed one."""
    ratio = pathwise / jnp.where(smoothed == 0, 1e-30, smoothed)
    return jnp.where((ratio > 0.5) & (ratio < 2.0), pathwise, smoothed)


def estimate_gradient(
    est: Estimator, z, base: Params, batch: ScenarioSet, cfg: Config, objective: Objective,
    space: GainSpace, key,
) -> tuple[LossTerms, jax.Array, int]:  # fmt: skip
    """(LossTerms at z (batch means), gradient estimate f32[n], forward batches used)."""
    z = jnp.asarray(z, jnp.float32)
    mean = partial(jax.tree_util.tree_map, lambda x: jnp.mean(x, axis=0))
    out_terms, path, smooth, used = None, None, None, 0
    if est.pathwise:
        trunc = est.truncate_s if est.name == "truncated" else None
        terms, grads = per_scenario_grads(z, base, batch, cfg, objective, space, trunc)
        out_terms, path = mean(terms), combine_pathwise(grads, est.name, est.trim)
        used += 1
    if est.zeroth_order:
        u = smoothing_directions(key, z.shape[0], est.directions)
        zs = jnp.concatenate([z[None], z + est.sigma * u, z - est.sigma * u])
        terms = population_objective(zs, base, batch, cfg, objective, space)
        j = u.shape[0]
        smooth = smoothed_from_losses(u, terms.total[1 : 1 + j], terms.total[1 + j :], est.sigma)
        out_terms = out_terms or jax.tree_util.tree_map(lambda x: x[0], terms)
        used += zs.shape[0]
    if est.name == "smoothed":
        return out_terms, smooth, used
    idx = fd_indices(est, space)
    if idx:
        fd = central_differences(z, idx, est.fd_step, base, batch, cfg, objective, space)
        path = path.at[jnp.asarray(idx)].set(fd)
        used += 2 * len(idx)
    if est.name == "mixed":
        return out_terms, mix(path, smooth), used
    return out_terms, path, used
