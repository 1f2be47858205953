"""Drone dynamics, one navigation tick at a time.

Point mass (default): first-order velocity tracking with an acceleration limit,

    a = clip_norm((v_cmd + ε - v) / T_v, a_max),   v' = v + a·dt,   x' = x + (v + v')/2 · dt,

with T_v = ``Physics.vel_time_constant`` (0.3 s) and a_max = ``Physics.max_accel`` (6 m/s²): a
small multirotor under a velocity controller reaches 95 % of a step in about 1 s. ε ~ N(0,
``vel_noise_std``²) per tick and axis models the velocity tracking error of the paper's real
drones (~0.3 m/s; off by default).

Rigid-body quadrotors (``Config.dynamics`` = "quadrotor" or "mjx") live in `quadrotor`;
`make_dynamics` gives every model the same (init, step) interface for `sim`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from goflock_jax.numerics import safe_norm
from goflock_jax.params import Config
from goflock_jax.physics import Physics, default_physics
from goflock_jax.types import pytree_dataclass


def point_mass_step(
    pos: jax.Array,
    vel: jax.Array,
    v_cmd: jax.Array,
    dt: float,
    time_constant: float,
    max_accel: float,
    vel_noise_std: float = 0.0,
    key: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Advance positions/velocities f32[M,3] one tick of dt seconds under v_cmd f32[M,3];
    time_constant, max_accel, vel_noise_std: numbers or traced f32[] (no noise without key)."""
    # Written as XLA rewrites it for constant T_v and a_max (times the float32 reciprocal, the
    # constant factor multiplied into the clip first), so traced values give the same bits; the
    # noise is added to the error, so that v_cmd - vel fuses as it does without noise.
    error = v_cmd - vel
    if key is not None:
        error = error + vel_noise_std * jax.random.normal(key, error.shape, error.dtype)
    inv_t = 1.0 / time_constant
    norm = safe_norm(error * inv_t)[..., None]
    accel = error * (jnp.minimum(1.0, max_accel / jnp.maximum(norm, 1e-12)) * inv_t)
    new_vel = vel + accel * dt
    new_pos = pos + 0.5 * (vel + new_vel) * dt
    return new_pos, new_vel


@pytree_dataclass
class PointMass:
    """Point-mass state: pos, vel f32[M,3]."""

    pos: jax.Array
    vel: jax.Array


class Dynamics(NamedTuple):
    """init(pos f32[M,3]) -> state; step(state, v_cmd f32[M,3], key) -> state (one nav tick).

    Every state has ``.pos`` and ``.vel`` (f32[M,3]); quadrotor states also ``.rot``.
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
    """
    physics = default_physics() if physics is None else physics
    if cfg.dynamics == "point":

        def init(pos):
            return PointMass(pos, jnp.zeros_like(pos))

        def step(state, v_cmd, key):
            pos, vel = point_mass_step(
                state.pos, state.vel, v_cmd, cfg.dt, physics.vel_time_constant,
                physics.max_accel, physics.vel_noise_std, key,
            )  # fmt: skip
            return PointMass(pos, vel)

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

    def quad_step(state, v_cmd, key):
        v_cmd = tracking_noise(physics.vel_noise_std, v_cmd, key)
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
        return quad.step_fn(state, v_cmd, state.yaw_des + jnp.clip(error, -step, step))

    return Dynamics(lambda pos: quad.init_fn(pos), quad_step)
