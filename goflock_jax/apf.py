"""GO-Flock's artificial potential field (paper eqs. 1-5), for one agent.

Everything here is a pure function of one agent, its neighbours and its `Percept`; `sim` vmaps
it over agents. Notation follows the paper: p_{i-j} = x_i - x_j, hats are unit vectors.

Choices the paper leaves open (documented in the README; each a Config field, so the
``readings`` sweep can measure what the paper's conclusions depend on):
- eq. 1's "min-max scaling" of |v_des| to [-φmax, φmax] (``Config.readings.eq1_scaling``): "norm"
  (default) clamps the norm, v_des ← v_des · min(1, φmax / |v_des|), keeping the direction;
  "axis" clips each component to [-φmax, φmax] (the direction may turn, |v| ≤ √3 φmax).
- eq. 5 applies "when the agent is within a certain distance from the nearest obstacle"
  (``Config.readings.eq5_gate``): "obstacle" (default) while |p_{i-w2}| < σs, w2 being the nearest
  obstacle point; "either" while min(|p_{w4-w3}|, |p_{i-w2}|) < σs, i.e. while either term of
  eq. 4 pushes. See `eq5_gate_distance` for why σs.
- which part eq. 5 removes (``Config.readings.eq5_sides``): "both" (default, the equation as
  printed) removes the whole component along n̂ = p̂(w4-w3); "obstacle-ward" (the text: "remove
  v_ij's components that align with p̂(w3-w4)") removes it only where it points toward the
  obstacle, v_ij·n̂ < 0, since n̂ points from the obstacle point w3 to the path point w4.
- the |N| nearest neighbours are chosen by true distance each tick (ties by index).

Smooth surrogates (tuning only). With ``temperature`` T > 0 the hard parts are replaced by
smooth functions that tend to the paper's form as T → 0 (tested): the dead band and the eq. 5
gate by a logistic step σ(x/T), max(x, 0) by T·softplus(x/T), min(a, b) by -T·log(e^{-a/T} +
e^{-b/T}) (eq. 3 and the φmax clamp), and nearest-neighbour selection by weights
σ((d_mid - d_j)/T) over every other agent, d_mid halfway between the |N|-th and (|N|+1)-th
nearest distances. T is in the units of the thresholded quantity (m, or m/s for the clamp).
T = 0 (the default everywhere) is the exact form.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from goflock_jax import native
from goflock_jax.numerics import TINY, safe_norm, safe_unit
from goflock_jax.params import READING_CHOICES, Config
from goflock_jax.physics import default_physics
from goflock_jax.types import Params, Percept, pytree_dataclass

EQ5_GATES = READING_CHOICES["eq5_gate"]
EQ5_SIDES = READING_CHOICES["eq5_sides"]
EQ1_SCALINGS = READING_CHOICES["eq1_scaling"]


def nearest_neighbours(pos: jax.Array, i: jax.Array, k: int) -> jax.Array:
    """Indices int32[k] of the k agents nearest agent i (excluding i), nearest first, ties to
    the lower index. pos: f32[M,3]."""
    d2 = jnp.sum((pos - pos[i]) ** 2, axis=-1)
    return k_smallest(jnp.where(jnp.arange(pos.shape[0]) == i, jnp.inf, d2), k)


def flock_neighbours(pos: jax.Array, k: int, kernels: str = "xla") -> jax.Array:
    """int32[M,k], row i `nearest_neighbours` (pos, i, k) for every agent of pos f32[M,3]: one
    pairwise table instead of one gather of p_i per agent. ``kernels`` (`Config.kernels`):
    "native" / "auto" select by the C++ kernel where it runs (`native.flock_neighbours`, the
    same indices), "xla" (default) by the argmin rounds below."""
    if native.use_native(kernels):
        return native.flock_neighbours(pos, k)
    d2 = jnp.sum((pos[None, :, :] - pos[:, None, :]) ** 2, axis=-1)
    return k_smallest(jnp.where(jnp.eye(pos.shape[0], dtype=bool), jnp.inf, d2), k)


def k_smallest(d2: jax.Array, k: int) -> jax.Array:
    """Indices int32[..., k] of the k smallest entries of each row of d2 f32[..., M], smallest
    first, ties to the lower index (the order of `lax.top_k` of -d2), by k rounds of argmin.
    Timed against top_k on the CPU (bench/tick.py), it was 2.1x at load 12 but 0.77-0.96x on
    a quiet machine: not a measured speed-up (docs/known.md, "After the merge")."""
    columns = jnp.arange(d2.shape[-1])
    picks = [jnp.zeros(d2.shape[:-1] + (0,), jnp.int32)]  # k = 0: no neighbours
    for _ in range(k):
        j = jnp.argmin(d2, axis=-1)
        picks.append(j[..., None].astype(jnp.int32))
        d2 = jnp.where(columns == j[..., None], jnp.inf, d2)
    return jnp.concatenate(picks, axis=-1)


def soft_step(x: jax.Array, temperature: float = 0.0) -> jax.Array:
    """1[x > 0], or the logistic σ(x/T) when T > 0."""
    if temperature == 0.0:
        return (x > 0).astype(jnp.result_type(x, jnp.float32))
    return jax.nn.sigmoid(x / temperature)


def soft_relu(x: jax.Array, temperature: float = 0.0) -> jax.Array:
    """max(x, 0), or T·softplus(x/T) when T > 0."""
    if temperature == 0.0:
        return jnp.maximum(x, 0.0)
    return temperature * jax.nn.softplus(x / temperature)


def soft_min(a: jax.Array, b: jax.Array, temperature: float = 0.0) -> jax.Array:
    """min(a, b), or -T·log(e^{-a/T} + e^{-b/T}) when T > 0."""
    if temperature == 0.0:
        return jnp.minimum(a, b)
    return -temperature * jnp.logaddexp(-a / temperature, -b / temperature)


def neighbour_term(
    params: Params, p_i: jax.Array, p_j: jax.Array, temperature: float = 0.0
) -> jax.Array:
    """Eq. 2: v_ij = φn (τ - |p_{i-j}|) p̂_{i-j} outside the dead band |τ - |p_{i-j}|| ≤ β.

    p_i: f32[3], p_j: f32[..., 3] → f32[..., 3] (m/s).
    """
    rel = p_i - p_j
    error = params.tau - safe_norm(rel)
    active = soft_step(jnp.abs(error) - params.beta, temperature)
    return (active * params.phi_n * error)[..., None] * safe_unit(rel)


def goal_term(
    params: Params, p_i: jax.Array, target: jax.Array, temperature: float = 0.0
) -> jax.Array:
    """Eq. 3: min(φg |p_{target-i}|, φg) p̂_{target-i}; target is w1, or g when g is visible."""
    rel = target - p_i
    return soft_min(params.phi_g * safe_norm(rel), params.phi_g, temperature) * safe_unit(rel)


def obstacle_term(
    params: Params, p_i: jax.Array, percept: Percept, use_w2=True, use_w34=True,
    temperature: float = 0.0,
):  # fmt: skip
    """Eq. 4: φo (max(σs-|p_{w4-w3}|,0)/σs p̂_{w4-w3} + max(σs-|p_{i-w2}|,0)/σs p̂_{i-w2})."""
    rel34 = percept.w4 - percept.w3
    rel2 = p_i - percept.w2
    push34 = soft_relu(params.sigma_s - safe_norm(rel34), temperature) / params.sigma_s
    push2 = soft_relu(params.sigma_s - safe_norm(rel2), temperature) / params.sigma_s
    v = jnp.zeros(3, p_i.dtype)
    if use_w34:
        v = v + push34 * safe_unit(rel34)
    if use_w2:
        v = v + push2 * safe_unit(rel2)
    return params.phi_o * v


def project_out(
    v: jax.Array, direction: jax.Array, sides: str = "both", temperature: float = 0.0
) -> jax.Array:
    """Eq. 5 for each row of v (f32[..., 3]), n̂ = unit(direction) pointing away from the
    obstacle: "both" v - (v·n̂) n̂; "obstacle-ward" v - min(v·n̂, 0) n̂ (only a component toward
    the obstacle is removed; min(·, 0) is smoothed as -T·softplus(-x/T) when T > 0)."""
    n = safe_unit(direction)
    along = jnp.sum(v * n, axis=-1, keepdims=True)
    if sides == "obstacle-ward":
        along = -soft_relu(-along, temperature)
    elif sides != "both":
        raise ValueError(f"eq5_sides {sides!r}; allowed: {list(EQ5_SIDES)}")
    return v - along * n


def eq5_gate_distance(p_i: jax.Array, percept: Percept, gate: str = "obstacle") -> jax.Array:
    """The distance that switches eq. 5 on below σs (m).

    "obstacle": |p_{i-w2}|, the agent's distance to its nearest obstacle (the text's "within a
    certain distance from the nearest obstacle"). The paper names no distance; σs is the one
    it gives for obstacles ("pushes Agent i away from the obstacle if they come within a
    safety distance σs", eq. 4), so eq. 5 acts exactly where eq. 4's w2 term pushes.
    "either": min(|p_{w4-w3}|, |p_{i-w2}|), on while either term of eq. 4 is active; since w1
    is a tangent point of the inflated obstacle, |p_{w4-w3}| < σs almost whenever g is hidden.
    """
    d2 = safe_norm(p_i - percept.w2)
    if gate == "obstacle":
        return d2
    if gate == "either":
        return jnp.minimum(safe_norm(percept.w4 - percept.w3), d2)
    raise ValueError(f"eq5_gate {gate!r}; allowed: {list(EQ5_GATES)}")


def apply_eq5(
    params: Params, v_nbr: jax.Array, direction: jax.Array, distance: jax.Array,
    sides: str = "both", temperature: float = 0.0,
) -> jax.Array:  # fmt: skip
    """ṽ_ij (f32[K,3]): eq. 5 along ``direction`` where ``distance`` < σs, else v_ij."""
    projected = project_out(v_nbr, direction, sides, temperature)
    if temperature == 0.0:
        return jnp.where(distance < params.sigma_s, projected, v_nbr)
    near = soft_step(params.sigma_s - distance, temperature)
    return v_nbr + near * (projected - v_nbr)


def clamp_speed(v: jax.Array, phi_max: jax.Array, temperature: float = 0.0) -> jax.Array:
    """Scale v so that |v| ≤ φmax, keeping its direction (eq. 1's scaling, "norm")."""
    speed = safe_norm(v)
    if temperature == 0.0:
        return v * jnp.minimum(1.0, phi_max / jnp.maximum(speed, TINY))
    return safe_unit(v) * soft_min(speed, phi_max, temperature)


def scale_command(
    v: jax.Array, phi_max: jax.Array, scaling: str = "norm", temperature: float = 0.0
) -> jax.Array:
    """Eq. 1's scaling of v_des (f32[3]) to φmax: "norm" (`clamp_speed`) or "axis" (each
    component clipped to [-φmax, φmax]; smoothed with softplus ramps when T > 0)."""
    if scaling == "norm":
        return clamp_speed(v, phi_max, temperature)
    if scaling != "axis":
        raise ValueError(f"eq1_scaling {scaling!r}; allowed: {list(EQ1_SCALINGS)}")
    if temperature == 0.0:
        return jnp.clip(v, -phi_max, phi_max)
    return v - soft_relu(v - phi_max, temperature) + soft_relu(-v - phi_max, temperature)


def goflock_velocity(
    params: Params, p_i: jax.Array, neighbours: jax.Array, percept: Percept, goal: jax.Array,
    weights: jax.Array | None = None, temperature: float = 0.0, cfg: Config | None = None,
) -> jax.Array:  # fmt: skip
    """Eq. 1: v_des = v_goal + Σ_j ṽ_ij + v_obs, scaled to φmax.

    p_i: f32[3] agent position; neighbours: f32[K,3] positions of its |N| nearest neighbours
    (or of every agent, with soft selection ``weights`` f32[K]); goal: f32[3]. cfg: the
    readings of eqs. 1 and 5 (``eq5_gate``, ``eq5_sides``, ``eq1_scaling``; None: Config's
    defaults). Returns f32[3] (m/s).
    """
    cfg = Config() if cfg is None else cfg
    target = jnp.where(percept.goal_visible, goal, percept.w1)
    v_goal = goal_term(params, p_i, target, temperature)
    v_nbr = neighbour_term(params, p_i, neighbours, temperature)
    if weights is not None:
        v_nbr = weights[:, None] * v_nbr
    v_nbr = apply_eq5(
        params, v_nbr, percept.w4 - percept.w3,
        eq5_gate_distance(p_i, percept, cfg.readings.eq5_gate), cfg.readings.eq5_sides, temperature,
    )  # fmt: skip
    v_obs = obstacle_term(params, p_i, percept, temperature=temperature)
    v = v_goal + jnp.sum(v_nbr, axis=0) + v_obs
    return scale_command(v, params.phi_max, cfg.readings.eq1_scaling, temperature)


def soft_neighbour_weights(pos: jax.Array, i: jax.Array, k: int, temperature: float):
    """Smooth |N|-nearest selection: weights f32[M] over all agents (0 for i itself)."""
    m = pos.shape[0]
    d = safe_norm(pos - pos[i])
    d_others = jnp.where(jnp.arange(m) == i, jnp.inf, d)
    if k >= m - 1:
        return jnp.where(jnp.arange(m) == i, 0.0, 1.0)
    # The threshold moves with the distances (sort is continuous), and so does its gradient:
    # as a constant it would make every weight fall as agent i moves away from the whole
    # flock, a spurious feedback that grows ~25 % a tick over a flight (docs/tuning.md).
    ranked = jnp.sort(d_others)
    d_mid = 0.5 * (ranked[k - 1] + ranked[k]) if k > 0 else ranked[0] - 1.0
    return jnp.where(jnp.arange(m) == i, 0.0, jax.nn.sigmoid((d_mid - d_others) / temperature))


@pytree_dataclass
class AgentView:
    """What agent i knows when it computes its command (one agent; vmapped by
    `registry.flock_velocities`).

    i           int32[]     the agent's index
    pos         f32[M,3]    believed positions of the whole flock (poses are communicated)
    vel         f32[M,3]    believed velocities of the whole flock
    percepts    Percept     every agent's Percept (leaves [M, ...]); index i is agent i's own,
                            the others are for laws that use communicated flags (goal_visible)
    neighbours  int32[K]    indices of the |N| nearest neighbours
    goal        f32[3]      common goal g
    cfg         Config      static run configuration, for laws with constants (None in
                            hand-built views: such laws then use Config's defaults)
    physics     Physics     traced physical model, for laws with physical constants (None in
                            hand-built views: the defaults)
    """

    i: jax.Array
    pos: jax.Array
    vel: jax.Array
    percepts: Percept
    neighbours: jax.Array
    goal: jax.Array
    cfg: object = dataclasses.field(default=None, metadata=dict(static=True))
    physics: object = None

    @property
    def own(self) -> Percept:
        return jax.tree_util.tree_map(lambda x: x[self.i], self.percepts)


def view_config(view: AgentView) -> Config:
    """A view's Config (Config's defaults for hand-built views without one)."""
    return Config() if view.cfg is None else view.cfg


def view_physics(view: AgentView):
    """A view's Physics (the defaults for hand-built views without one)."""
    return default_physics() if view.physics is None else view.physics


def view_temperature(view: AgentView) -> float:
    """The smooth-surrogate temperature of a view's Config (0: the exact form)."""
    return view_config(view).smooth_temperature


def goflock_law(params: Params, view: AgentView) -> jax.Array:
    """GO-Flock (eqs. 1-5 with w1..w4)."""
    cfg, temperature = view_config(view), view_temperature(view)
    p_i = view.pos[view.i]
    if temperature == 0.0:
        nbrs = view.pos[view.neighbours]
        return goflock_velocity(params, p_i, nbrs, view.own, view.goal, cfg=cfg)
    k = view.neighbours.shape[0]
    weights = soft_neighbour_weights(view.pos, view.i, k, temperature)
    return goflock_velocity(
        params, p_i, view.pos, view.own, view.goal, weights, temperature, cfg=cfg
    )
