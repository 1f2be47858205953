"""The paper's reference controllers (the laws only; `registry` maps names to laws).

Every law has the signature ``law(params, view: apf.AgentView) -> f32[3]`` (a velocity command,
clamped to φmax) and is selected by ``Config.controller`` through
``registry.CONTROLLER_FUNCTIONS``.

Controllers (paper, Baseline Comparisons and Ablation Study):

``baseline``
    Eqs. 1-5 with w1 = g fixed and the virtual agents w3/w4 removed; no perception module. So
    eq. 3 always attracts to g and eq. 4 keeps only its w2 term (w2, the nearest obstacle point,
    is still sensed). The paper says "the baseline follows Eqs. 1-5": with w3/w4 gone, eq. 5
    keeps the only obstacle direction left, p̂(i-w2) (as ablation mode 2 does), applied while
    |p_{i-w2}| < σs — ``Config.baselines.baseline_eq5`` (default on), for baseline and mcguire
    alike.
    With it off (eq. 5 dropped with w3/w4), every Experiment 1 and 2 flight collides: the
    neighbours behind push the front drones (eq. 2, up to 18 m/s each) harder than eq. 4 can
    push back (at most 12 m/s), which is not the behaviour the paper reports for its Baseline.

``mcguire``
    Baseline + a siphoning velocity C_siphon that pulls stuck agents toward free ones (our
    reconstruction of McGuire et al.'s Algorithm 1 from the GO-Flock paper's description; the
    original algorithm is not available to us). Every choice:

    * free agent: its goal is in line of sight (``Percept.goal_visible``, the paper's "proxy
      signal (e.g., goal visibility)"); the flag is communicated, so every agent knows every
      other agent's flag (``AgentView.percepts``).
    * stuck test (memoryless): agent i is stuck when it does not see g and its progress toward g
      is slow, ``v_i · p̂(g - i) < Physics.siphon_stuck_speed`` (0.5 m/s). An agent pressed
      against an obstacle (the APF local minimum) has near-zero progress; once it is siphoned
      sideways its progress stays low, so the test needs no memory and does not chatter. At
      rest at t = 0 every blind agent counts as stuck for the ~0.2 s it needs to accelerate
      (the price of having no memory). A latched flag would need a per-agent controller state
      carried across ticks in ``sim`` (not needed, not done).
    * chain rule: hop count h over the directed |N|-nearest-neighbour graph (the APF's own
      neighbour sets, recomputed from the communicated positions), h_j = 0 for a free agent,
      h_j = 1 + min over k ∈ N_j of h_k otherwise (Bellman-Ford, M rounds); agents with no
      path to a free agent have h = ∞. A stuck agent with finite h siphons toward its
      neighbour of smallest h, the nearest one on ties — i.e. toward its nearest free neighbour
      when it has one ("the blue arrow pointing from the stuck agent to the nearest free
      agent"), else along the chain of stuck neighbours that leads to one.
    * siphon: C_siphon = ``Physics.siphon_gain`` · p̂(target - i), a constant-magnitude pull
      added to the Baseline's sum before the φmax clamp. Free agents and stuck agents without a
      chain get no siphon.
    * gain: tuned as the paper did "for reasonable performance", on Experiment 1's wall (9
      drones, runs 0-7 of seed 0, φmax = 2) with ``baseline_eq5 = true`` (with eq. 5 off
      every flight collides with the wall whatever the gain, see docs/results.md). Success /
      CS / AV: gain 1: 8/8, 0.74, 1.23 m/s; 2: 7/8, 0.79, 1.32;
      4: 6/8, 0.84, 1.39; 8: 4/8, 0.86, 1.44. A stronger siphon drags stuck agents into the
      wall corner (the paper's Fig. 4D failure), so we keep the largest gain whose tuning runs
      all succeed: 1 m/s (``Physics.siphon_gain`` default). Those tuning worlds are study seed
      0; every reported sweep is evaluated on study seed 1 (``seed = 1`` in sweeps/*.toml),
      whose worlds SeedSequence([1, run]) were not seen while tuning.

``ablation-1`` / ``ablation-2`` / ``ablation-3`` (paper, Obstacle Avoidance Ablation Study)
    GO-Flock's perception (w1 from the planner) with obstacle avoidance reduced:
    (1) eqs. 4 and 5 off; (2) eq. 4 keeps only its w2 term and eq. 5 projects out p̂(i-w2)
    (applied while |p_{i-w2}| < σs, the only distance this mode has); (3) eq. 4's w2 term off,
    eq. 5 exactly as GO-Flock's (p̂(w4-w3), gated by ``Config.readings.eq5_gate``). With the default
    gate ("obstacle", |p_{i-w2}| < σs) modes 2 and 3 switch eq. 5 on at the same distance.

Every law that uses eq. 5 reads ``Config.readings.eq5_sides`` (both / obstacle-ward, see apf.py) for
its projection direction, and every eqs. 1-5 law scales its command to φmax as
``Config.readings.eq1_scaling`` says; Olfati-Saber's command is not eq. 1 and keeps the norm clamp.

``olfati-saber``
    Olfati-Saber (2006), Algorithm 3: u_i = u^α + u^β + u^γ (an acceleration), see
    `olfati_saber_acceleration` for the terms and `OS` for the constants. Mapped to our
    velocity-command interface as v_cmd = v_i + T u_i with T = ``Physics.vel_time_constant``
    (the first-order velocity tracker then accelerates at u_i), clamped to φmax.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from goflock_jax import apf
from goflock_jax.apf import (
    AgentView,
    apply_eq5,
    clamp_speed,
    goal_term,
    neighbour_term,
    obstacle_term,
    scale_command,
)
from goflock_jax.numerics import safe_unit
from goflock_jax.params import Config
from goflock_jax.types import Params, Percept

# --------------------------------------------------------------------------------------------
# GO-Flock variants: eqs. 1-5 with terms switched off
# --------------------------------------------------------------------------------------------


def apf_sum(
    params: Params, p_i, neighbours, percept: Percept, target, *, use_w2: bool, use_w34: bool,
    projection: str | None, cfg: Config | None = None,
) -> jax.Array:  # fmt: skip
    """Eq. 1's sum before the scaling, with switchable terms (all switches are static).

    target: the attraction point of eq. 3 (w1 or g). projection: None (no eq. 5), "w34"
    (GO-Flock's p̂(w4-w3), gated by ``cfg.readings.eq5_gate``) or "w2" (p̂(i-w2), gated by |p_{i-w2}|
    < σs, the only distance it has). ``cfg.readings.eq5_sides`` applies to both (None: defaults).
    """
    cfg = Config() if cfg is None else cfg
    v_nbr = neighbour_term(params, p_i, neighbours)
    if projection == "w34":
        gate = apf.eq5_gate_distance(p_i, percept, cfg.readings.eq5_gate)
        v_nbr = apply_eq5(params, v_nbr, percept.w4 - percept.w3, gate, cfg.readings.eq5_sides)
    elif projection == "w2":
        gate = apf.eq5_gate_distance(p_i, percept, "obstacle")
        v_nbr = apply_eq5(params, v_nbr, p_i - percept.w2, gate, cfg.readings.eq5_sides)
    elif projection is not None:
        raise ValueError(f"projection {projection!r}; allowed: None, 'w34', 'w2'")
    v = goal_term(params, p_i, target) + jnp.sum(v_nbr, axis=0)
    if use_w2 or use_w34:
        v = v + obstacle_term(params, p_i, percept, use_w2=use_w2, use_w34=use_w34)
    return v


def _percept_target(view: AgentView) -> jax.Array:
    own = view.own
    return jnp.where(own.goal_visible, view.goal, own.w1)


_cfg = apf.view_config


def _scaled(params: Params, view: AgentView, v: jax.Array) -> jax.Array:
    """Eq. 1's scaling to φmax as the view's Config reads it (``eq1_scaling``)."""
    return scale_command(v, params.phi_max, _cfg(view).readings.eq1_scaling)


def _own(view: AgentView):
    return view.pos[view.i], view.pos[view.neighbours], view.own


def baseline_sum(params: Params, view: AgentView) -> jax.Array:
    """The Baseline's eq. 1 sum (before the clamp): g-attraction, eq. 2, eq. 4's w2 term; with
    ``Config.baselines.baseline_eq5`` also eq. 5 along p̂(i-w2) (gated by |p_{i-w2}| < σs)."""
    p_i, nbrs, own = _own(view)
    projection = "w2" if _cfg(view).baselines.baseline_eq5 else None
    return apf_sum(
        params, p_i, nbrs, own, view.goal, use_w2=True, use_w34=False, projection=projection,
        cfg=_cfg(view),
    )  # fmt: skip


def baseline_law(params: Params, view: AgentView) -> jax.Array:
    """Baseline: eqs. 1-5 with w1 = g, w3/w4 removed, no perception module; eq. 5 along
    p̂(i-w2) while ``Config.baselines.baseline_eq5`` (the default), none without it."""
    return _scaled(params, view, baseline_sum(params, view))


def ablation1_law(params: Params, view: AgentView) -> jax.Array:
    """Ablation mode 1: GO-Flock without obstacle repulsion (eqs. 4 and 5 off)."""
    p_i, nbrs, own = _own(view)
    v = apf_sum(
        params, p_i, nbrs, own, _percept_target(view), use_w2=False, use_w34=False,
        projection=None, cfg=_cfg(view),
    )  # fmt: skip
    return _scaled(params, view, v)


def ablation2_law(params: Params, view: AgentView) -> jax.Array:
    """Ablation mode 2: w2 only (eq. 4's w2 term; eq. 5 along p̂(i-w2))."""
    p_i, nbrs, own = _own(view)
    v = apf_sum(
        params, p_i, nbrs, own, _percept_target(view), use_w2=True, use_w34=False,
        projection="w2", cfg=_cfg(view),
    )  # fmt: skip
    return _scaled(params, view, v)


def ablation3_law(params: Params, view: AgentView) -> jax.Array:
    """Ablation mode 3: w3/w4 only (eq. 4's w2 term off; eq. 5 as GO-Flock's)."""
    p_i, nbrs, own = _own(view)
    v = apf_sum(
        params, p_i, nbrs, own, _percept_target(view), use_w2=False, use_w34=True,
        projection="w34", cfg=_cfg(view),
    )  # fmt: skip
    return _scaled(params, view, v)


# --------------------------------------------------------------------------------------------
# McGuire-style siphoning
# --------------------------------------------------------------------------------------------

NO_CHAIN = 2**20  # hop count of an agent with no neighbour chain to a free agent


def hop_counts(free: jax.Array, neighbour_idx: jax.Array) -> jax.Array:
    """Hops to the nearest free agent along directed neighbour edges i → j ∈ N_i.

    free: bool[M]; neighbour_idx: int32[M,K]. Returns int32[M]: 0 for free agents,
    1 + min_{j ∈ N_i} h_j otherwise, NO_CHAIN where no chain exists.
    """
    m, k = neighbour_idx.shape
    h0 = jnp.where(free, 0, NO_CHAIN).astype(jnp.int32)
    if k == 0:
        return h0

    def relax(_, h):
        through = jnp.minimum(jnp.min(h[neighbour_idx], axis=1) + 1, NO_CHAIN)
        return jnp.where(free, 0, through).astype(jnp.int32)

    return jax.lax.fori_loop(0, m, relax, h0)


def siphon_velocity(view: AgentView, gain: float, stuck_speed: float) -> jax.Array:
    """C_siphon of agent i (f32[3]); zero unless i is stuck and has a chain to a free agent."""
    i, pos = view.i, view.pos
    k = view.neighbours.shape[0]
    if k == 0:
        return jnp.zeros(3, pos.dtype)
    free = view.percepts.goal_visible
    everyone = apf.flock_neighbours(pos, k)
    hops = hop_counts(free, everyone)
    mine = hops[view.neighbours]
    # Neighbours come nearest first (apf.k_smallest), so argmin picks the nearest on ties.
    best = jnp.argmin(mine)
    target = pos[view.neighbours[best]]
    p_i, v_i = pos[i], view.vel[i]
    progress = jnp.dot(v_i, safe_unit(view.goal - p_i))
    stuck = ~free[i] & (progress < stuck_speed)
    on = stuck & (mine[best] < NO_CHAIN)
    return jnp.where(on, gain * safe_unit(target - p_i), 0.0)


def mcguire_law(params: Params, view: AgentView) -> jax.Array:
    """Baseline + C_siphon (our reconstruction of McGuire et al.; see the module docstring)."""
    physics = apf.view_physics(view)
    c = siphon_velocity(view, physics.siphon_gain, physics.siphon_stuck_speed)
    return _scaled(params, view, baseline_sum(params, view) + c)


# --------------------------------------------------------------------------------------------
# Olfati-Saber (2006), Algorithm 3
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class OlfatiSaberConstants:
    """Constants of Olfati-Saber's Algorithm 3 (his simulation values where he gives them).

    eps       σ-norm parameter ε (paper: 0.1)
    a, b      φ's action-function constants, 0 < a ≤ b (paper: 5, 5 → c = 0)
    h_alpha   bump-function plateau of the α-α adjacency (paper: 0.2)
    h_beta    bump-function plateau of the α-β adjacency (paper: 0.9)
    kappa     r = κ d, interaction range over lattice distance (paper: 1.2)
    d_beta    d' = d_beta · d, desired agent-obstacle distance (paper: 0.6)
    r_beta    r' = r_beta · d' (paper: κ = 1.2)
    c1_alpha, c1_beta  gradient gains relative to c1_gamma; the paper prescribes only
              c1^α < c1^γ < c1^β, we take 1/4 and 4.
    c1_gamma = 4 φmax² (our choice): the free-flight terminal speed of the γ term with critical
              damping c2 = 2√c1 is c1/c2 = √c1 / 2 = φmax.
    Every c2 = 2√c1 (the paper's choice). d is GO-Flock's τ.
    """

    eps: float = 0.1
    a: float = 5.0
    b: float = 5.0
    h_alpha: float = 0.2
    h_beta: float = 0.9
    kappa: float = 1.2
    d_beta: float = 0.6
    r_beta: float = 1.2
    c1_alpha_rel: float = 0.25
    c1_beta_rel: float = 4.0


OS = OlfatiSaberConstants()


def sigma_norm(z: jax.Array, eps: float = OS.eps) -> jax.Array:
    """||z||_σ = (√(1 + ε||z||²) - 1) / ε over the last axis (f32[..., 3] → f32[...])."""
    return (jnp.sqrt(1.0 + eps * jnp.sum(z * z, axis=-1)) - 1.0) / eps


def sigma_norm_of_distance(d, eps: float = OS.eps):
    """σ-norm of a vector of length d (a scalar)."""
    return (jnp.sqrt(1.0 + eps * d * d) - 1.0) / eps


def sigma_grad(z: jax.Array, eps: float = OS.eps) -> jax.Array:
    """σ_ε(z) = ∇||z||_σ = z / √(1 + ε||z||²) (f32[..., 3])."""
    return z / jnp.sqrt(1.0 + eps * jnp.sum(z * z, axis=-1, keepdims=True))


def sigma_1(z):
    """σ1(z) = z / √(1 + z²), elementwise on scalars."""
    return z / jnp.sqrt(1.0 + z * z)


def sigma_1_vec(z: jax.Array) -> jax.Array:
    """σ1 of a vector: z / √(1 + ||z||²) over the last axis (the γ term's bounded pull)."""
    return z / jnp.sqrt(1.0 + jnp.sum(z * z, axis=-1, keepdims=True))


def bump(z, h: float):
    """ρ_h(z): 1 on [0, h), ½(1 + cos(π (z-h)/(1-h))) on [h, 1], 0 elsewhere."""
    mid = 0.5 * (1.0 + jnp.cos(jnp.pi * (z - h) / (1.0 - h)))
    return jnp.where((z >= 0) & (z < h), 1.0, jnp.where((z >= h) & (z <= 1.0), mid, 0.0))


def phi(z, a: float = OS.a, b: float = OS.b):
    """Uneven sigmoid φ(z) = ½[(a+b) σ1(z+c) + (a-b)], c = |a-b| / √(4ab)."""
    c = abs(a - b) / (4.0 * a * b) ** 0.5
    return 0.5 * ((a + b) * sigma_1(z + c) + (a - b))


def phi_alpha(z, r_alpha, d_alpha, h: float = OS.h_alpha):
    """φ_α(z) = ρ_h(z / r_α) φ(z - d_α) (z, r_α, d_α in σ-norm units)."""
    return bump(z / r_alpha, h) * phi(z - d_alpha)


def phi_beta(z, d_b, h: float = OS.h_beta):
    """φ_β(z) = ρ_h(z / d_β) (σ1(z - d_β) - 1) (repulsive only)."""
    return bump(z / d_b, h) * (sigma_1(z - d_b) - 1.0)


def olfati_saber_gains(phi_max):
    """(c1α, c2α, c1β, c2β, c1γ, c2γ) for a speed limit φmax (see `OlfatiSaberConstants`)."""
    c1g = 4.0 * phi_max**2
    c1a, c1b = OS.c1_alpha_rel * c1g, OS.c1_beta_rel * c1g
    return c1a, 2 * jnp.sqrt(c1a), c1b, 2 * jnp.sqrt(c1b), c1g, 2 * jnp.sqrt(c1g)


def beta_agent(p_i, v_i, w2):
    """β-agent of the obstacle nearest agent i: position q̂ = w2 (the nearest obstacle point),
    velocity p̂ = P v_i with P = I - â âᵀ, â = p̂(i - w2) the obstacle normal (the agent's
    velocity projected on the obstacle's tangent plane, as Olfati-Saber's wall/sphere cases)."""
    n = safe_unit(p_i - w2)
    return w2, v_i - jnp.dot(v_i, n) * n


def olfati_saber_acceleration(params: Params, view: AgentView) -> jax.Array:
    """Algorithm 3's u_i = u^α + u^β + u^γ (m/s²).

    u^α = c1α Σ_j φ_α(||q_j - q_i||_σ) n_ij + c2α Σ_j a_ij (p_j - p_i), over every other agent
          (the bump function a_ij = ρ_h(||q_j - q_i||_σ / r_α) limits it to the r-disk);
    u^β = c1β φ_β(||q̂ - q_i||_σ) n̂_i + c2β b_i (p̂ - p_i), one β-agent (q̂, p̂) from w2;
    u^γ = -c1γ σ1(q_i - g) - c2γ p_i, the γ-agent resting at the goal.
    n_ij = σ_ε(q_j - q_i); d = τ, r = κ d, d' = 0.6 d; σ-norm ranges r_α, d_α, d_β.
    """
    c1a, c2a, c1b, c2b, c1g, c2g = olfati_saber_gains(params.phi_max)
    i, pos, vel = view.i, view.pos, view.vel
    q_i, p_i = pos[i], vel[i]
    d = params.tau
    r_alpha = sigma_norm_of_distance(OS.kappa * d)
    d_alpha = sigma_norm_of_distance(d)
    d_b = sigma_norm_of_distance(OS.d_beta * d)

    rel = pos - q_i  # q_j - q_i, f32[M,3]
    z = sigma_norm(rel)
    others = jnp.arange(pos.shape[0]) != i
    a_ij = jnp.where(others, bump(z / r_alpha, OS.h_alpha), 0.0)
    grad = jnp.where(others[:, None], phi_alpha(z, r_alpha, d_alpha)[:, None] * sigma_grad(rel), 0)
    u_alpha = c1a * jnp.sum(grad, axis=0) + c2a * jnp.sum(a_ij[:, None] * (vel - p_i), axis=0)

    q_b, p_b = beta_agent(q_i, p_i, view.own.w2)
    rel_b = q_b - q_i
    z_b = sigma_norm(rel_b)
    b_i = bump(z_b / d_b, OS.h_beta)
    u_beta = c1b * phi_beta(z_b, d_b) * sigma_grad(rel_b) + c2b * b_i * (p_b - p_i)

    u_gamma = -c1g * sigma_1_vec(q_i - view.goal) - c2g * p_i
    return u_alpha + u_beta + u_gamma


def olfati_saber_law(params: Params, view: AgentView) -> jax.Array:
    """Olfati-Saber Algorithm 3 as a velocity command v_i + T u_i, clamped to φmax."""
    t = apf.view_physics(view).vel_time_constant
    u = olfati_saber_acceleration(params, view)
    return clamp_speed(view.vel[view.i] + t * u, params.phi_max)
