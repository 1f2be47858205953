"""Drone dynamics, one navigation tick at a time.

Point mass (default): first-order velocity tracking with an acceleration limit,

    a = clip_norm((v_cmd + ε - v) / T_v, a_max),   v' = v + a·dt,   x' = x + (v + v')/2 · dt,

with T_v = ``Physics.vel_time_constant`` (0.3 s) and a_max = ``Physics.max_accel`` (6 m/s²): a
small multirotor under a velocity controller reaches 95 % of a step in about 1 s. ε ~ N(0,
``vel_noise_std``²) per tick and axis models the velocity tracking error of the paper's real
drones (~0.3 m/s; off by default).

Actuation spread and wind (docs/wind.md; every default leaves the flight exactly as without):
each drone's T_v and a_max are the Physics values times factors drawn once per flight, uniform
in [1 - s, 1 + s]; the air moves at w = mean wind + an Ornstein-Uhlenbeck gust shared by the
flock and adds the acceleration ``wind_drag``·w after the clip (to the rigid bodies: the force
m·``wind_drag``·w at the centre of mass). The velocity loops are the closed loops identified in
still air, their drag inside them, so the wind adds only the push of the moving air: exactly 0
in still air, and continuous in the wind.

Rigid-body quadrotors (``Config.dynamics`` = "quadrotor" or "mjx") live in `quadrotor`;
`make_dynamics` gives every model the same (init, step) interface for `sim`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax.checks import is_concrete
from goflock_jax.numerics import safe_norm
from goflock_jax.params import Config
from goflock_jax.physics import Physics, default_physics
from goflock_jax.types import pytree_dataclass, replace


def point_mass_step(
    pos: jax.Array,
    vel: jax.Array,
    v_cmd: jax.Array,
    dt: float,
    time_constant: float,
    max_accel: float,
    vel_noise_std: float = 0.0,
    key: jax.Array | None = None,
    external_accel: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Advance positions/velocities f32[M,3] one tick of dt seconds under v_cmd f32[M,3];
    time_constant, max_accel: numbers, traced f32[] or one per drone f32[M]; vel_noise_std a
    number or traced f32[] (no noise without key); external_accel f32[M,3] (m/s², e.g. the
    wind) is added after the clip: the velocity controller's limit does not cap it."""
    # Written as XLA rewrites it for constant T_v and a_max (times the float32 reciprocal, the
    # constant factor multiplied into the clip first), so traced values give the same bits; the
    # noise is added to the error, so that v_cmd - vel fuses as it does without noise.
    error = v_cmd - vel
    if key is not None:
        error = error + vel_noise_std * jax.random.normal(key, error.shape, error.dtype)
    inv_t = 1.0 / _per_drone(time_constant)
    norm = safe_norm(error * inv_t)[..., None]
    accel = error * (jnp.minimum(1.0, _per_drone(max_accel) / jnp.maximum(norm, 1e-12)) * inv_t)
    if external_accel is not None:
        accel = accel + external_accel
    new_vel = vel + accel * dt
    new_pos = pos + 0.5 * (vel + new_vel) * dt
    return new_pos, new_vel


def _per_drone(x):
    """One value per drone f32[M] as a column f32[M,1] against f32[M,3]; scalars as they are."""
    return x[:, None] if jnp.ndim(x) == 1 else x


@pytree_dataclass
class PointMass:
    """Point-mass state: pos, vel f32[M,3]; each drone's vel_time_constant, max_accel f32[M]
    (s, m/s²: the Physics values times its spread factors); gust f32[M,3] (m/s, `gust_step`)."""

    pos: jax.Array
    vel: jax.Array
    vel_time_constant: jax.Array
    max_accel: jax.Array
    gust: jax.Array


# fold_in data of the keys drawn from a dynamics key (the tick's draws use the key itself)
_SPREAD_KEY_DATA, _GUST_KEY_DATA = 1, 2


def spread_factors(spread, n: int, key: jax.Array | None) -> jax.Array:
    """f32[n] factors uniform in [1 - spread, 1 + spread] (spread: number or traced f32[] in
    [0, 1)); exactly 1 where spread is 0 or without a key."""
    if key is None:
        return jnp.ones((n,), jnp.float32)
    return 1.0 + spread * jax.random.uniform(key, (n,), jnp.float32, -1.0, 1.0)


def mean_wind(physics: Physics) -> jax.Array:
    """f32[3] mean air velocity (m/s): wind_speed toward wind_direction, horizontal."""
    heading = physics.wind_direction
    return physics.wind_speed * jnp.stack(
        [jnp.cos(heading), jnp.sin(heading), jnp.zeros_like(heading)]
    )


def initial_gust(physics: Physics, n: int, key: jax.Array | None) -> jax.Array:
    """f32[n,3] gust at t = 0, drawn from the stationary law N(0, gust_std²) per axis (one
    draw shared by the flock, so the process is stationary from the start); 0 without a key."""
    if key is None:
        return jnp.zeros((n, 3), jnp.float32)
    draw = physics.gust_std * jax.random.normal(key, (3,), jnp.float32)
    return jnp.broadcast_to(draw, (n, 3))


def gust_step(gust: jax.Array, physics: Physics, dt: float, key: jax.Array | None) -> jax.Array:
    """The Ornstein-Uhlenbeck gust f32[...,3] dt seconds later, discretised exactly:
    g' = g·e^(-dt/τ) + σ·sqrt(1 - e^(-2dt/τ))·N(0, 1) per axis, one draw shared by the flock
    (τ = gust_time_constant, σ = gust_std; without a key only the decay)."""
    rate = dt / physics.gust_time_constant
    decayed = gust * jnp.exp(-rate)
    if key is None:
        return decayed
    kick = physics.gust_std * jnp.sqrt(-jnp.expm1(-2.0 * rate))
    return decayed + kick * jax.random.normal(key, (3,), jnp.float32)


def _dynamics_key(key: jax.Array | None, data: int) -> jax.Array | None:
    return None if key is None else jax.random.fold_in(key, data)


NOISE_STD = {"pos": "pos_noise_std", "vel": "vel_noise_std", "gust": "gust_std"}


def noise_drawn(cfg: Config) -> frozenset:
    """The sources a rollout draws per tick under ``cfg.noise_draws`` ("auto", unresolved:
    every one)."""
    if cfg.noise_draws == "auto":
        return frozenset(NOISE_STD)
    return frozenset() if cfg.noise_draws == "none" else frozenset(cfg.noise_draws.split("+"))


def resolve_noise(cfg: Config, physics: Physics) -> Config:
    """cfg with ``noise_draws`` resolved for an entry point to pass on as a static argument:
    "auto" draws a source unless its std is a concrete scalar 0 (a traced leaf: tuning's
    gradient; an f32[B] leaf: --vary / --randomize, one value per scenario, always draw), so
    that a std of 0 costs no random numbers. A std of 0 draws exactly nothing either way
    (`_believed`, `point_mass_step`, `gust_step`), so the results are the same bit for bit.
    An explicit choice that omits a source whose concrete std is not 0 is a ValueError."""

    def skippable(name):
        std = getattr(physics, NOISE_STD[name])
        return is_concrete(std) and np.ndim(std) == 0 and float(std) == 0.0

    if cfg.noise_draws != "auto":
        for name in sorted(set(NOISE_STD) - noise_drawn(cfg)):
            std = getattr(physics, NOISE_STD[name])
            if is_concrete(std) and np.any(np.asarray(std) != 0):
                raise ValueError(
                    f"Config.noise_draws = {cfg.noise_draws!r} draws no {name} noise, but "
                    f"Physics.{NOISE_STD[name]} = {np.asarray(std).tolist()} asks for it: use "
                    "noise_draws = 'auto' or a choice that includes it"
                )
        return cfg
    drawn = [name for name in NOISE_STD if not skippable(name)]
    return dataclasses.replace(cfg, noise_draws="+".join(drawn) if drawn else "none")


class Dynamics(NamedTuple):
    """init(pos f32[M,3], key=None) -> state; step(state, v_cmd f32[M,3], key) -> state (one
    nav tick). init's key draws what is fixed for a flight (the spread factors, the initial
    gust); step's key the tick's noise (tracking noise, the gust's kick); None: no draws.
    Only the sources of ``cfg.noise_draws`` (`noise_drawn`) are drawn.

    Every state has ``.pos``, ``.vel`` (f32[M,3]) and ``.gust``; quadrotor states also ``.rot``.
    """

    init: Callable
    step: Callable


_HEADING_MIN_SPEED = 0.3  # m/s: below this a quadrotor keeps its yaw


def tracking_noise(std, v_cmd: jax.Array, key: jax.Array | None) -> jax.Array:
    """v_cmd + std·N(0, 1) per agent and axis; exactly v_cmd where std (traced) is 0 or
    without a key."""
    if key is None:
        return v_cmd
    noisy = v_cmd + std * jax.random.normal(key, v_cmd.shape, v_cmd.dtype)
    return jnp.where(std == 0.0, v_cmd, noisy)


def make_dynamics(cfg: Config, world=None, physics: Physics | None = None) -> Dynamics:
    """The drone model named by ``cfg.dynamics``, stepping one navigation tick (1/nav_hz s).
    ``world`` (a World, traced or not) is needed by MJX under ``collision_response =
    "contact"``: its obstacles become MuJoCo geoms (`quadrotor.contact_mj_model`).
    ``physics`` (traced Physics; None: the defaults) gives the time constant, the acceleration
    and yaw-rate limits, the tracking noise and the contact sphere's radius.

    - ``point``: `point_mass_step`.
    - ``quadrotor`` / ``mjx``: the rigid-body X-frame of `quadrotor` (JAX twin / MuJoCo MJX)
      under its cascaded velocity controller at ``cfg.physics_hz``; the yaw follows the
      horizontal velocity command (nose forward, so a body-fixed camera looks where the drone
      goes) at most at ``physics.max_yaw_rate``, held when the command is slower than 0.3 m/s.
      Velocity tracking noise, when configured, perturbs the command as for the point mass.

    Wind (every model): the gust is held over a tick, then advanced by `gust_step`.
    """
    physics = default_physics() if physics is None else physics
    drawn = noise_drawn(cfg)

    def vel_key(key):  # the tick's key of the tracking noise (None: not drawn)
        return key if "vel" in drawn else None

    def gust_key(key):  # the key of the gust's draw (None: only its decay)
        return _dynamics_key(key, _GUST_KEY_DATA) if "gust" in drawn else None

    if cfg.dynamics == "point":

        def init(pos, key=None):
            n = pos.shape[0]
            k_spread = _dynamics_key(key, _SPREAD_KEY_DATA)
            k_tau, k_accel = (None, None) if key is None else jax.random.split(k_spread)
            return PointMass(
                pos, jnp.zeros_like(pos),
                physics.vel_time_constant * spread_factors(
                    physics.vel_time_constant_spread, n, k_tau),
                physics.max_accel * spread_factors(physics.max_accel_spread, n, k_accel),
                initial_gust(physics, n, gust_key(key)),
            )  # fmt: skip

        def step(state, v_cmd, key):
            # in still air +0.0 (mean_wind's +0 absorbs the gust's signed zeros): it can turn only
            # an acceleration of -0.0 into +0.0, which vel (from +0, and a sum is -0.0 only of
            # two -0.0) never tells apart
            push = physics.wind_drag * (mean_wind(physics) + state.gust)
            pos, vel = point_mass_step(
                state.pos, state.vel, v_cmd, cfg.dt, state.vel_time_constant, state.max_accel,
                physics.vel_noise_std, vel_key(key), push,
            )  # fmt: skip
            gust = gust_step(state.gust, physics, cfg.dt, gust_key(key))
            return PointMass(pos, vel, state.vel_time_constant, state.max_accel, gust)

        return Dynamics(init, step)

    from goflock_jax import quadrotor

    # under contact, MJX touches the world's obstacles as geoms (the others: contact.project)
    touching = cfg.dynamics == "mjx" and cfg.collision_response == "contact"
    if touching and world is None:
        raise ValueError("dynamics = 'mjx' with collision_response = 'contact' needs the world")
    quad = quadrotor.make_quadrotor_dynamics(
        cfg.dynamics, cfg.dt, cfg.physics_hz, obstacles=world if touching else None,
        drone_radius=physics.drone_radius,
    )  # fmt: skip
    wind = quadrotor.Wind(mean_wind(physics), physics.wind_drag)

    def quad_init(pos, key=None):
        state = quad.init_fn(pos)
        gust = initial_gust(physics, pos.shape[0], gust_key(key))
        return replace(state, gust=gust)

    def quad_step(state, v_cmd, key):
        v_cmd = tracking_noise(physics.vel_noise_std, v_cmd, vel_key(key))
        moving = safe_norm(v_cmd[:, :2]) > _HEADING_MIN_SPEED
        # where() on the inputs too: arctan2's gradient at (0, 0) is NaN.
        heading = jnp.arctan2(
            jnp.where(moving, v_cmd[:, 1], 0.0), jnp.where(moving, v_cmd[:, 0], 1.0)
        )
        # Turn toward the heading at a bounded yaw rate: yaw steps of up to π (a command that
        # reverses) otherwise saturate the attitude loop and cost the drone its track.
        error = jnp.where(moving, heading - state.yaw_des, 0.0)
        error = jnp.arctan2(jnp.sin(error), jnp.cos(error))  # wrap to (-π, π]
        # rate / nav_hz, one float32 division (the barrier keeps XLA from multiplying by
        # 1/nav_hz instead): for the default rates the float32 of rate·dt, as a constant rate gave
        step = physics.max_yaw_rate / jax.lax.optimization_barrier(jnp.float32(cfg.nav_hz))
        state = quad.step_fn(state, v_cmd, state.yaw_des + jnp.clip(error, -step, step), wind)
        gust = gust_step(state.gust, physics, cfg.dt, gust_key(key))
        return replace(state, gust=gust)

    return Dynamics(quad_init, quad_step)
