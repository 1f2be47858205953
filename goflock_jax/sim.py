"""Rollouts: the step pipeline assembled once from `Config`, run over time, vmapped over
scenarios.

Time is organised in perception periods: the Percept is refreshed at the start of each period
(``Config.perception_hz``, 5 Hz) and the APF + dynamics tick runs ``perception_period`` times
inside it (``Config.nav_hz``, 30 Hz). Nesting the loops, instead of a ``lax.cond`` every tick,
keeps the 5 Hz saving under ``vmap`` (a batched cond evaluates both branches).

Two loop forms share one period body:
- ``rollout`` (evaluation) runs a ``lax.while_loop`` over periods that stops as soon as every
  scenario in the batch has ended, so short episodes do not pay for the time limit;
- ``rollout_scan`` runs all periods with ``lax.scan`` and is reverse-differentiable (tuning).
Both record the same `Trajectory`: after a scenario ends its state is frozen and ``active`` is
False, so finished scenarios neither move nor distort the metrics.

What the laws see each tick (`flock_view`): the shared table of the drones' estimates, or
under the radio model (``Config.comm_model``, resolved by `comm.resolve` at the entry points)
each receiver's table of broadcast, delayed and lossy states (`comm`; docs/communication.md).

Episode end (per scenario): every agent within ``goal_radius`` of g, a collision (if
``collision_response`` is "stop"), or the time limit. Under "contact" the point mass and the
quadrotor twin are kept out of the obstacles by `contact.project` after every tick (MJX: by
MuJoCo's contacts), and a touch counts as a collision like any obstacle within
``collision_radius``.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax import comm, contact, geometry, perception, registry
from goflock_jax import world as world_lib
from goflock_jax.checks import check_keys, check_rollout
from goflock_jax.dynamics import make_dynamics, noise_drawn
from goflock_jax.numerics import TINY, safe_norm
from goflock_jax.params import Config
from goflock_jax.physics import Physics, broadcast_physics, default_physics
from goflock_jax.types import Params, Percept, Trajectory, World, pytree_dataclass, replace

_INIT_KEY_DATA = 2**31  # fold_in data of the perception init key (periods use 0, 1, ...)
_DYNAMICS_KEY_DATA = 2**31 + 1  # ... of the dynamics init key (per-flight draws: docs/wind.md)
_POSE_KEY_DATA = 2**31 + 2  # ... of the initial pose error (pos_noise_tau > 0)


@pytree_dataclass
class _Carry:
    body: object  # the dynamics state (see dynamics.make_dynamics): .pos, .vel f32[M,3]
    done: jax.Array  # bool[]
    min_interagent: jax.Array  # f32[] at the current (frozen) state
    min_obstacle: jax.Array  # f32[]
    perception: object  # the perception backend's state (see perception.BACKENDS)
    converged: jax.Array  # bool[]: every plan so far reached its fixed point
    surface: object  # contact.Surface at body.pos under kinematic contact, else None
    comm: object = None  # comm.CommState under comm_model "radio", else None
    pose_error: object = None  # f32[M,3]: each drone's position error (pos_noise_tau > 0)


@pytree_dataclass
class _Record:
    """One tick's recorded values (leading axes added by the loops)."""

    pos: jax.Array
    vel: jax.Array
    active: jax.Array
    min_interagent: jax.Array
    min_obstacle: jax.Array
    w1: jax.Array


def min_pairwise_distance(pos: jax.Array) -> jax.Array:
    """Smallest distance between two rows of pos f32[M,3] (+inf when M = 1: no pair).

    `safe_norm` of the smallest squared distance: the norm is a non-decreasing function of the
    square (sqrt is correctly rounded), so this is the smallest norm bit for bit, one square
    root instead of M²."""
    m = pos.shape[0]
    diff = pos[:, None, :] - pos[None, :, :]
    sq = jnp.min(jnp.where(jnp.eye(m, dtype=bool), jnp.inf, jnp.sum(diff * diff, axis=-1)))
    nonzero = sq > TINY  # as safe_norm
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def min_obstacle_distance(world: World, pos: jax.Array) -> jax.Array:
    """Smallest signed distance from any drone centre to an obstacle surface."""
    return jnp.min(jax.vmap(lambda p: geometry.signed_distance(world, p))(pos))


def initial_perception(params: Params, cfg: Config, world: World, key: jax.Array):
    """The perception backend's initial state of a rollout with this key (for the known map:
    the rasterised, planned map). Pass it as ``perception_state`` to reuse it across calls."""
    return perception.init_perception(params, cfg, world, jax.random.fold_in(key, _INIT_KEY_DATA))


# Backends whose state never changes during a rollout (the known map): `rollout_scan` keeps it
# out of the scan carry, so the backward pass does not store one copy per perception period.
STATIC_PERCEPTION_STATE = ("known",)


def _kinematic_contact(cfg: Config) -> bool:
    """Contact enforced by `contact.project` (MJX has MuJoCo's contacts instead)."""
    return cfg.collision_response == "contact" and cfg.dynamics != "mjx"


def _obstacle_clearance(cfg: Config, world: World, pos: jax.Array):
    """(min_obstacle f32[], contact.Surface or None): one geometry pass at pos f32[M,3]."""
    if not _kinematic_contact(cfg):
        return min_obstacle_distance(world, pos), None
    surf = contact.surface(world, pos)
    return jnp.min(surf.sd[:, 0]), surf


def _initial_carry(
    params: Params, cfg: Config, world: World, key: jax.Array, perception_state=None,
    physics: Physics | None = None,
) -> _Carry:  # fmt: skip
    physics = default_physics() if physics is None else physics
    pos = world.starts.astype(jnp.float32)
    if perception_state is None:
        perception_state = initial_perception(params, cfg, world, key)
    min_obstacle, surf = _obstacle_clearance(cfg, world, pos)
    dynamics_key = jax.random.fold_in(key, _DYNAMICS_KEY_DATA)
    body = make_dynamics(cfg, world, physics).init(pos, dynamics_key)
    radio = (
        comm.init(pos, body.vel, cfg.comm_buffer_ticks) if comm.uses_radio(cfg, physics) else None
    )
    noise = jax.random.normal(jax.random.fold_in(key, _POSE_KEY_DATA), pos.shape, pos.dtype)
    pose_error = jnp.where(physics.pos_noise_tau > 0.0, physics.pos_noise_std * noise, 0.0)
    return _Carry(
        body=body,
        done=jnp.array(False),
        min_interagent=min_pairwise_distance(pos),
        min_obstacle=min_obstacle,
        perception=perception_state,
        converged=jnp.array(True),
        surface=surf,
        comm=radio,
        pose_error=pose_error,
    )


def _believed(physics: Physics, cfg: Config, pos, error, key, advance=True):
    """(positions as the agents measure them f32[M,3], the pose error to carry f32[M,3]).

    UWB-like Gaussian noise of std σ = pos_noise_std (exactly pos where σ = 0, or without a
    key: no draw). With pos_noise_tau τ = 0 it is drawn afresh with ``key`` (white; ``error``
    passes through). With τ > 0 each drone's error e follows a first-order Gauss-Markov
    process of stationary std σ, stepped once per navigation tick dt: e' = a·e + σ·sqrt(1 - a²)·n,
    a = exp(-dt/τ) (``advance`` False: the same tick's error again, for the tick after a
    perception update)."""
    if key is None:
        return pos, error
    std, tau = physics.pos_noise_std, physics.pos_noise_tau
    n = jax.random.normal(key, pos.shape, pos.dtype)
    correlated = tau > 0.0
    lag = (1.0 / cfg.nav_hz) / jnp.where(correlated, tau, 1.0)  # dt/τ (no 0/0 where τ = 0)
    stepped = jnp.exp(-lag) * error + std * jnp.sqrt(-jnp.expm1(-2.0 * lag)) * n
    error = jnp.where(correlated & advance, stepped, error)
    # The white estimate keeps its own expression pos + σ·n (not pos + error): XLA then
    # rounds it the same whether or not the correlated branch is beside it.
    white = jnp.where(std == 0.0, pos, pos + std * n)
    believed = jnp.where(correlated & (std != 0.0), pos + error, white)
    return believed, error


def _pose_key(cfg: Config, key):
    """key where ``cfg.noise_draws`` draws the pose noise, else None (`dynamics.noise_drawn`)."""
    return key if "pos" in noise_drawn(cfg) else None


def flock_view(cfg: Config, physics: Physics, period_key, k, t, body, radio, pose_error):
    """What the laws see at tick t of period k: (pos, vel, radio', k_vel, pose_error'). pos/vel
    are the shared table f32[M,3] of estimates (pose noise drawn with the tick's key; the
    correlated pose error steps here, except at t = 0: the period's perception update stepped
    it) when radio is None, else each receiver's table f32[M,M,3] after `comm.step` (radio' its
    new state); k_vel is the tick's key of the dynamics' noise (None when ``cfg.noise_draws``
    draws no tick noise and there is no radio: then no key is derived at all)."""
    if radio is None and not noise_drawn(cfg):
        return body.pos, body.vel, None, None, pose_error
    tick_key = jax.random.fold_in(period_key, t)
    k_pos, k_vel = jax.random.split(tick_key)
    pos, pose_error = _believed(
        physics, cfg, body.pos, pose_error, _pose_key(cfg, k_pos), advance=t > 0
    )
    vel = body.vel
    if radio is not None:
        n = k * cfg.perception_period + t
        k_comm = jax.random.fold_in(tick_key, comm.COMM_KEY_DATA)  # the noise keys unchanged
        radio, pos, vel = comm.step(radio, n, pos, vel, physics, cfg, k_comm)
    return pos, vel, radio, k_vel, pose_error


def _period(
    params: Params, cfg: Config, world: World, key, k, carry: _Carry, may_be_done=True,
    physics: Physics | None = None,
):  # fmt: skip
    """One perception period: refresh Percepts, then ``perception_period`` navigation ticks
    (``physics``: the traced physical model; None: the defaults).

    ``may_be_done`` (static): the scenario may have ended before this period (``rollout_scan``
    runs every period), so the perception state must stay frozen. ``rollout``'s while loop
    runs no period of an ended scenario (under ``vmap`` too: a batched while loop keeps the
    carry of the rows whose condition is false), which saves a select over every drone's maps.
    """
    physics = default_physics() if physics is None else physics
    period_key = jax.random.fold_in(key, k)
    # Tick keys use data 0..period-1; the perception update uses data `period`.
    k_pose, k_sense = jax.random.split(jax.random.fold_in(period_key, cfg.perception_period))
    believed, pose_error = _believed(
        physics, cfg, carry.body.pos, carry.pose_error, _pose_key(cfg, k_pose)
    )
    pstate, percepts, converged = perception.update_perception(
        params, cfg, world, carry.perception, believed, carry.body.vel, k_sense,
        getattr(carry.body, "rot", None), physics,
    )  # fmt: skip
    converged = carry.converged & converged
    if may_be_done:
        pstate, converged, pose_error = _freeze(
            carry.done,
            (carry.perception, carry.converged, carry.pose_error),
            (pstate, converged, pose_error),
        )
    # The ticks carry no perception state: it is reattached once, after them.
    carry = replace(carry, perception=None, converged=converged, pose_error=pose_error)
    dynamics = make_dynamics(cfg, world, physics)

    def tick(c: _Carry, t):
        seen_pos, seen_vel, radio, k_vel, pose_error = flock_view(
            cfg, physics, period_key, k, t, c.body, c.comm, c.pose_error
        )
        v_cmd = registry.flock_velocities(
            params, cfg.controller, cfg.n_neighbours, seen_pos, seen_vel, percepts, world.goal,
            cfg=cfg, physics=physics,
        )  # fmt: skip
        body = dynamics.step(c.body, v_cmd, k_vel)
        if _kinematic_contact(cfg):
            pos, vel = contact.project(c.surface, body.pos, body.vel, physics.drone_radius)
            body = replace(body, pos=pos, vel=vel)
        pos = body.pos
        min_inter = min_pairwise_distance(pos)
        min_obs, surf = _obstacle_clearance(cfg, world, pos)
        collided = (min_inter < cfg.collision_radius) | (min_obs < cfg.collision_radius)
        arrived = jnp.all(safe_norm(pos - world.goal) < cfg.goal_radius)
        ended = arrived | (collided & (cfg.collision_response == "stop"))
        stepped = _Carry(
            body, ended, min_inter, min_obs, c.perception, c.converged, surf, radio, pose_error
        )
        new = _freeze(c.done, c, stepped)
        record = _Record(
            pos=new.body.pos, vel=new.body.vel, active=~c.done, min_interagent=new.min_interagent,
            min_obstacle=new.min_obstacle, w1=percepts.w1,
        )  # fmt: skip
        return new, record

    carry, records = jax.lax.scan(tick, carry, jnp.arange(cfg.perception_period))
    return replace(carry, perception=pstate), records


def _freeze(done, old, new):
    """Keep `old` where the episode had already ended (a finished scenario does not move)."""
    return jax.tree_util.tree_map(lambda o, n: jnp.where(done, o, n), old, new)


def _n_periods(cfg: Config) -> int:
    return -(-cfg.n_ticks // cfg.perception_period)


def _record_block(n_periods: int) -> int:
    """Periods per record block of `rollout` (static): about sqrt(n_periods), which balances the
    per-period writes of a block buffer against the per-block writes of the full one."""
    return math.isqrt(n_periods - 1) + 1  # ceil(sqrt(n_periods)), n_periods >= 1


def _trajectory(records: _Record, converged) -> Trajectory:
    """Flatten [periods, ticks, ...] records into a Trajectory over T ticks."""
    flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), records)
    return Trajectory(
        pos=flat.pos, vel=flat.vel, active=flat.active, min_interagent=flat.min_interagent,
        min_obstacle=flat.min_obstacle, w1=flat.w1, planner_converged=converged,
    )  # fmt: skip


def rollout(
    params: Params, cfg: Config, world: World, key: jax.Array, perception_state=None, *,
    physics: Physics | None = None,
) -> Trajectory:  # fmt: skip
    """Simulate one scenario until it ends (while-loop form; not reverse-differentiable).

    params: Params (scalar leaves); world: World of one scenario; key: PRNG key for noise;
    perception_state: optional precomputed `initial_perception` (built here when None);
    physics: the physical and sensor model (scalar leaves; None: `physics.default_physics`).
    Returns a Trajectory of T = n_periods × perception_period ticks.
    Concrete inputs are checked first (`checks.check_rollout`: a ValueError naming the field).
    """
    physics = default_physics() if physics is None else physics
    check_rollout(params, cfg, world, physics=physics)
    cfg = comm.resolve(cfg, physics)
    carry0 = _initial_carry(params, cfg, world, key, perception_state, physics)
    n_periods = _n_periods(cfg)
    block = _record_block(n_periods)
    n_blocks = -(-n_periods // block)
    _, record_shape = jax.eval_shape(
        lambda: _period(params, cfg, world, key, 0, carry0, physics=physics)
    )

    def zeros(periods):
        return jax.tree_util.tree_map(
            lambda s: jnp.zeros((periods,) + s.shape, s.dtype), record_shape
        )

    def running(k, carry):
        return (k < n_periods) & ~carry.done

    def period_body(state):
        k, carry, j, rows = state
        carry, rec = _period(params, cfg, world, key, k, carry, may_be_done=False, physics=physics)
        rows = jax.tree_util.tree_map(lambda b, r: b.at[j].set(r), rows, rec)
        return k + 1, carry, j + 1, rows

    def block_body(state):
        # The periods of one block write a block-sized buffer, which is written into the full
        # one once per block: under vmap a batched while loop selects its whole carry on every
        # iteration, and a full t_max buffer in the per-period loop cost as much as the flight.
        first, carry, bufs = state
        k, carry, _, rows = jax.lax.while_loop(
            lambda s: (s[2] < block) & running(s[0], s[1]), period_body,
            (first, carry, 0, zeros(block)),
        )  # fmt: skip
        bufs = jax.tree_util.tree_map(
            lambda full, part: jax.lax.dynamic_update_slice_in_dim(full, part, first, 0),
            bufs, rows,
        )  # fmt: skip
        return k, carry, bufs

    k_end, final, buffers = jax.lax.while_loop(
        lambda s: running(s[0], s[1]), block_body, (0, carry0, zeros(n_blocks * block))
    )
    buffers = jax.tree_util.tree_map(lambda b: b[:n_periods], buffers)
    # Periods never run (the scenario had ended) hold the frozen final state, exactly what
    # running them would have recorded, so a scenario alone equals the same one in a batch.
    written = jnp.arange(n_periods) < k_end
    frozen = _Record(
        pos=final.body.pos, vel=final.body.vel, active=jnp.array(False),
        min_interagent=final.min_interagent, min_obstacle=final.min_obstacle,
        w1=buffers.w1[jnp.maximum(k_end - 1, 0), -1],
    )  # fmt: skip

    def fill(buf, last):
        mask = written.reshape((n_periods,) + (1,) * (buf.ndim - 1))
        return jnp.where(mask, buf, last)

    buffers = jax.tree_util.tree_map(fill, buffers, frozen)
    return _trajectory(buffers, final.converged)


def rollout_scan(
    params: Params, cfg: Config, world: World, key: jax.Array, perception_state=None, *,
    physics: Physics | None = None,
) -> Trajectory:  # fmt: skip
    """Same simulation as `rollout` over the full time limit, with ``lax.scan`` (differentiable
    in params and physics; each period is rematerialised on the backward pass by
    ``jax.checkpoint``). perception_state: optional precomputed `initial_perception` (built
    here when None); physics as in `rollout`. Concrete inputs are checked first."""
    physics = default_physics() if physics is None else physics
    check_rollout(params, cfg, world, physics=physics)
    cfg = comm.resolve(cfg, physics)
    carry0 = _initial_carry(params, cfg, world, key, perception_state, physics)
    fixed = cfg.perception in STATIC_PERCEPTION_STATE
    pstate = carry0.perception

    @jax.checkpoint
    def body(carry, k):
        if not fixed:
            return _period(params, cfg, world, key, k, carry, physics=physics)
        carry, record = _period(
            params, cfg, world, key, k, replace(carry, perception=pstate), physics=physics
        )
        return replace(carry, perception=None), record

    if fixed:
        carry0 = replace(carry0, perception=None)
    final, records = jax.lax.scan(body, carry0, jnp.arange(_n_periods(cfg)))
    return _trajectory(records, final.converged)


# Scenarios per vmapped group of the known-map pipeline on the CPU (``scenario_loop`` "auto"):
# the groups run one after another, so a group's known maps and record buffers stay in cache
# through its flight and it stops when its own scenarios end (one vmap over 128 pillar
# scenarios ran ~2.7x slower per scenario than groups of 16 on this 2-core machine:
# docs/known.md, third round).
CPU_KNOWN_GROUP = 16


def scenario_loop(cfg: Config) -> str:
    """``Config.scenario_loop`` resolved: "auto" is "map" for the depth pipeline on the CPU
    (one scenario's maps stay in cache), "groups" (vmapped groups of ``CPU_KNOWN_GROUP``
    scenarios, one group after another) for the known map on the CPU, and "vmap" on
    accelerators always (a map would run the scenarios one after another on a device built
    for wide batches)."""
    if cfg.scenario_loop != "auto":
        return cfg.scenario_loop
    if jax.default_backend() != "cpu":
        return "vmap"
    return "map" if cfg.perception == "depth" else "groups"


def over_scenarios(cfg: Config, fn, *xs):
    """``fn`` applied to every row of the stacked arguments ``xs`` (leading axis B), as
    ``scenario_loop(cfg)`` says: one ``vmap``, a ``lax.map`` (scenarios one after another) or
    a ``lax.map`` over vmapped groups. Each scenario's trajectory is the same either way, bit
    for bit, under `goflock_jax.BATCH_IDENTITY_FLAGS` (without them XLA's CPU code rounds the
    norms differently at another batch width: docs/known.md, "Batch identity"; tested)."""
    loop = scenario_loop(cfg)
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if loop == "map":
        return jax.lax.map(lambda x: fn(*x), xs)
    if loop == "groups" and n > CPU_KNOWN_GROUP:
        return jax.lax.map(lambda x: fn(*x), xs, batch_size=CPU_KNOWN_GROUP)
    return jax.vmap(fn)(*xs)


def batch_rollout(
    params: Params, cfg: Config, worlds: World, keys: jax.Array, batched_params: bool = False,
    *, physics: Physics | None = None,
) -> Trajectory:  # fmt: skip
    """Run a batch of scenarios: worlds and keys stacked on a leading axis of size B; params
    shared (scalar leaves) or, with ``batched_params=True``, one set per scenario; each
    physics leaf a scalar (shared) or f32[B] (one value per scenario; None: the defaults).
    Concrete inputs are checked before the (cached) compile, as in `rollout`."""
    physics = default_physics() if physics is None else physics
    check_rollout(params, cfg, worlds, batched=True, batched_params=batched_params,
                  physics=physics)  # fmt: skip
    check_keys(keys, np.shape(worlds.starts)[0])
    cfg = comm.resolve(cfg, physics)
    worlds = world_lib.fit_capacity(
        worlds, drop_unused=world_lib.drops_unused_kinds(cfg.perception, cfg.dynamics)
    )
    return _batch_rollout(params, physics, cfg, worlds, keys, batched_params)


def rollout_scenarios(params, physics: Physics, cfg: Config, worlds: World, keys, batched_params):
    """`rollout` of every scenario of a stacked batch (`over_scenarios`), traceable; physics
    leaves scalar or f32[B] (broadcast to one value per scenario)."""
    rows = broadcast_physics(physics, np.shape(keys)[0])
    if batched_params:
        return over_scenarios(
            cfg, lambda p, ph, w, k: rollout(p, cfg, w, k, physics=ph), params, rows, worlds, keys
        )
    return over_scenarios(
        cfg, lambda ph, w, k: rollout(params, cfg, w, k, physics=ph), rows, worlds, keys
    )


@partial(jax.jit, static_argnames=("cfg", "batched_params"))
def _batch_rollout(params, physics, cfg, worlds, keys, batched_params):
    return rollout_scenarios(params, physics, cfg, worlds, keys, batched_params)


batch_rollout._cache_size = _batch_rollout._cache_size  # compiles so far (one per cfg, shape)

__all__ = [
    "Percept", "batch_rollout", "initial_perception", "over_scenarios", "rollout", "rollout_scan",
]  # fmt: skip
