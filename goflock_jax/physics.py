"""The physical and sensor model (`Physics`, traced), with validation.

`Physics` holds the continuous constants of the drones, their sensors and the reference
controllers' physical terms. It is a pytree of float32 leaves passed to the rollouts beside
`Params`: changing a value never recompiles, and in a batch each leaf is either a scalar
(shared) or f32[B] (one value per scenario). What stays static lives in `Config` (shapes, rates,
names, loop forms, and the task's definitions ``goal_radius`` / ``collision_radius``); the
table of every field is docs/config.md.

Every entry point validates here, before anything is compiled: a bad value raises a
``ValueError`` that names the field and its allowed range.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax.types import pytree_dataclass


@pytree_dataclass
class Physics:
    """Traced physical and sensor model; every field a float32 scalar (or f32[B] in a batch).

    vel_time_constant   point mass: first-order velocity tracking time constant T_v (s);
                        olfati-saber: the T of its velocity command v + T u
    max_accel           point mass: acceleration limit (m/s²)
    max_yaw_rate        quadrotor/mjx: the yaw follows the velocity command at most this fast
                        (rad/s)
    pos_noise_std       std of the position each agent believes (m; paper's UWB: 0.5)
    pos_noise_tau       correlation time of that position error (s): 0 draws it afresh at every
                        use (white); > 0 makes it a first-order Gauss-Markov process per drone
                        (a filtered estimate's slowly wandering error), stepped every tick
    vel_noise_std       std of the velocity tracking error (m/s; paper's drones: ~0.3)
    drone_radius        a drone is a sphere of this radius (m): its image under depth
                        perception, its body under collision_response = contact
    heading_gain        depth camera: fraction of the yaw error corrected per update, (0, 1]
    heading_min_speed   depth camera: below this horizontal speed it turns toward w1 (m/s)
    siphon_gain         mcguire: magnitude of the siphoning velocity C_siphon (m/s)
    siphon_stuck_speed  mcguire: a blind agent whose progress toward g is below this is
                        stuck (m/s)
    vel_time_constant_spread, max_accel_spread
                        point mass: each drone's T_v / a_max is the value above times a factor
                        drawn once per flight, uniform in [1 - s, 1 + s] (1)
    wind_speed          mean horizontal wind (m/s)
    wind_direction      where the mean wind blows toward, counter-clockwise from +x (rad)
    gust_std            stationary std of the Ornstein-Uhlenbeck gust, per axis, shared by the
                        flock (m/s)
    gust_time_constant  correlation time of the gust (s)
    wind_drag           drag per unit mass coupling the air to the drone: the wind adds the
                        acceleration wind_drag·w (1/s; the velocity loops hold the still-air
                        drag); docs/wind.md
    comm_hz             radio: each drone's broadcast is refreshed every round(nav_hz / comm_hz)
                        ticks (Hz; ≤ nav_hz); goflock_jax.comm, docs/communication.md
    comm_delay          radio: a received state is this old, round(comm_delay · nav_hz) ticks (s)
    packet_loss         radio: probability that a broadcast is lost, independently per sender,
                        receiver and broadcast; a receiver keeps the last state it got, [0, 1)
    """

    vel_time_constant: jax.Array
    max_accel: jax.Array
    max_yaw_rate: jax.Array
    pos_noise_std: jax.Array
    vel_noise_std: jax.Array
    drone_radius: jax.Array
    heading_gain: jax.Array
    heading_min_speed: jax.Array
    siphon_gain: jax.Array
    siphon_stuck_speed: jax.Array
    vel_time_constant_spread: jax.Array
    max_accel_spread: jax.Array
    wind_speed: jax.Array
    wind_direction: jax.Array
    gust_std: jax.Array
    gust_time_constant: jax.Array
    wind_drag: jax.Array
    comm_hz: jax.Array
    comm_delay: jax.Array
    packet_loss: jax.Array
    pos_noise_tau: jax.Array


PHYSICS_DEFAULTS = dict(
    vel_time_constant=0.3, max_accel=6.0, max_yaw_rate=1.5, pos_noise_std=0.0,
    vel_noise_std=0.0, drone_radius=0.15, heading_gain=0.5, heading_min_speed=0.3,
    siphon_gain=1.0, siphon_stuck_speed=0.5, vel_time_constant_spread=0.0, max_accel_spread=0.0,
    wind_speed=0.0, wind_direction=0.0, gust_std=0.0, gust_time_constant=2.0, wind_drag=0.3,
    comm_hz=30.0, comm_delay=0.0, packet_loss=0.0, pos_noise_tau=0.0,
)  # fmt: skip

# field → (lower, upper, lower inclusive, upper inclusive); upper may be inf (never inclusive).
PHYSICS_RANGES = {
    "vel_time_constant": (0.0, math.inf, False, False),
    "max_accel": (0.0, math.inf, False, False),
    "max_yaw_rate": (0.0, math.inf, False, False),
    "pos_noise_std": (0.0, math.inf, True, False),
    "vel_noise_std": (0.0, math.inf, True, False),
    "drone_radius": (0.0, math.inf, False, False),
    "heading_gain": (0.0, 1.0, False, True),
    "heading_min_speed": (0.0, math.inf, True, False),
    "siphon_gain": (0.0, math.inf, True, False),
    "siphon_stuck_speed": (0.0, math.inf, True, False),
    "vel_time_constant_spread": (0.0, 1.0, True, False),
    "max_accel_spread": (0.0, 1.0, True, False),
    "wind_speed": (0.0, math.inf, True, False),
    "wind_direction": (-math.inf, math.inf, False, False),
    "gust_std": (0.0, math.inf, True, False),
    "gust_time_constant": (0.0, math.inf, False, False),
    "wind_drag": (0.0, math.inf, True, False),
    "comm_hz": (0.0, math.inf, False, False),
    "comm_delay": (0.0, math.inf, True, False),
    "packet_loss": (0.0, 1.0, True, False),
    "pos_noise_tau": (0.0, math.inf, True, False),
}

# units of the fields (docs/config.md, study settings)
PHYSICS_UNITS = {
    "vel_time_constant": "s", "max_accel": "m/s²", "max_yaw_rate": "rad/s", "pos_noise_std": "m",
    "vel_noise_std": "m/s", "drone_radius": "m", "heading_gain": "1", "heading_min_speed": "m/s",
    "siphon_gain": "m/s", "siphon_stuck_speed": "m/s", "vel_time_constant_spread": "1",
    "max_accel_spread": "1", "wind_speed": "m/s", "wind_direction": "rad", "gust_std": "m/s",
    "gust_time_constant": "s", "wind_drag": "1/s",
    "comm_hz": "Hz", "comm_delay": "s", "packet_loss": "1", "pos_noise_tau": "s",
}  # fmt: skip


def range_text(lo: float, hi: float, lo_inclusive: bool, hi_inclusive: bool) -> str:
    right = "]" if hi_inclusive else ")"
    return f"{'[' if lo_inclusive else '('}{lo:g}, {'inf' if math.isinf(hi) else f'{hi:g}'}{right}"


def shown(value) -> float | list:
    """A float32 leaf as the shortest decimals that read back to it (0.3, not 0.30000001...)."""
    value = np.asarray(value, np.float32)
    flat = [float(str(v)) for v in value.ravel()]
    return flat[0] if value.ndim == 0 else np.reshape(flat, value.shape).tolist()


def physics_field_names() -> list[str]:
    return [f.name for f in dataclasses.fields(Physics)]


def comm_interval_ticks(comm_hz, nav_hz: float) -> jax.Array:
    """Ticks between two broadcasts, round(nav_hz / comm_hz) in float32 (int32, ≥ 1)."""
    ratio = jnp.float32(nav_hz) / jnp.asarray(comm_hz, jnp.float32)
    return jnp.maximum(jnp.round(ratio), 1.0).astype(jnp.int32)


def comm_delay_ticks(comm_delay, nav_hz: float) -> jax.Array:
    """A broadcast's delay in whole ticks, round(comm_delay · nav_hz) in float32 (int32)."""
    return jnp.round(jnp.asarray(comm_delay, jnp.float32) * jnp.float32(nav_hz)).astype(jnp.int32)


def ideal_link(physics: Physics, nav_hz: float) -> bool:
    """Concrete comm fields that make the radio exact: a broadcast every tick, no delay, no
    loss (every scenario of a batch); the rollouts then fly the ideal link (`comm`)."""
    return bool(
        np.all(np.asarray(comm_interval_ticks(physics.comm_hz, nav_hz)) == 1)
        and np.all(np.asarray(comm_delay_ticks(physics.comm_delay, nav_hz)) == 0)
        and np.all(np.asarray(physics.packet_loss) == 0)
    )


def _validate_comm(physics: Physics, cfg) -> None:
    """The communication fields against Config's rate, ring buffer and comm_model."""
    comm_hz = np.asarray(physics.comm_hz, np.float64)
    if not np.all(comm_hz <= cfg.nav_hz):
        raise ValueError(
            f"Physics.comm_hz = {shown(comm_hz)} must be at most Config.nav_hz = {cfg.nav_hz} "
            f"(allowed: (0, {cfg.nav_hz}] Hz; a drone broadcasts at most once per tick; its "
            f"default, {PHYSICS_DEFAULTS['comm_hz']:g} Hz, is the default nav_hz: a study at a "
            "lower nav_hz sets comm_hz too)"
        )
    delay = np.asarray(comm_delay_ticks(physics.comm_delay, cfg.nav_hz))
    if not np.all(delay < cfg.comm_buffer_ticks):
        largest = (cfg.comm_buffer_ticks - 1) / cfg.nav_hz
        raise ValueError(
            f"Physics.comm_delay = {shown(physics.comm_delay)} s needs {int(np.max(delay))} "
            f"ticks of history, more than Config.comm_buffer_ticks = {cfg.comm_buffer_ticks} "
            f"holds (allowed: delays up to {largest:g} s at nav_hz = {cfg.nav_hz}); raise "
            f"comm_buffer_ticks to at least {int(np.max(delay)) + 1}"
        )
    if cfg.comm_model == "ideal" and not ideal_link(physics, cfg.nav_hz):
        raise ValueError(
            f"Config.comm_model = 'ideal' flies a perfect link, but Physics.comm_hz = "
            f"{shown(physics.comm_hz)}, comm_delay = {shown(physics.comm_delay)}, packet_loss "
            f"= {shown(physics.packet_loss)} ask for the radio model: use comm_model = 'auto' "
            "or 'radio'"
        )


def in_range(name: str, value) -> bool:
    """Every entry of ``value`` (a number or an array) finite and inside Physics.name's range
    (`PHYSICS_RANGES`)."""
    lo, hi, lo_in, hi_in = PHYSICS_RANGES[name]
    value = np.asarray(value, dtype=np.float64)
    ok_lo = value >= lo if lo_in else value > lo
    ok_hi = value <= hi if hi_in else value < hi
    return bool(np.all(np.isfinite(value)) & np.all(ok_lo) & np.all(ok_hi))


def validate_physics(physics: Physics, cfg=None) -> Physics:
    """Raise ``ValueError`` naming the first out-of-range field (scalar or batched leaves); with
    a Config, also the rules across both (drone_radius < collision_radius under contact; the
    actuation spreads only under the point mass; the communication fields against nav_hz,
    comm_buffer_ticks and comm_model)."""
    for name in PHYSICS_RANGES:
        value = np.asarray(getattr(physics, name), dtype=np.float64)
        if value.ndim > 1 or not in_range(name, value):
            raise ValueError(
                f"Physics.{name} = {shown(value)} is outside the allowed range "
                f"{range_text(*PHYSICS_RANGES[name])} (finite; a scalar or one value per scenario)"
            )
    spread = [n for n in ("vel_time_constant_spread", "max_accel_spread")
              if np.any(np.asarray(getattr(physics, n)) != 0.0)]  # fmt: skip
    if cfg is not None and cfg.dynamics != "point" and spread:
        raise ValueError(
            f"Physics.{spread[0]} = {shown(getattr(physics, spread[0]))} applies to the point "
            f"mass only (allowed under dynamics = {cfg.dynamics!r}: 0); the rigid bodies' "
            "response comes from their own model (docs/quadrotor.md)"
        )
    if cfg is not None and cfg.collision_response == "contact":
        radius = np.asarray(physics.drone_radius, np.float64)
        if not np.all(radius < cfg.collision_radius):
            raise ValueError(
                f"Physics.drone_radius = {shown(radius)} must be below Config.collision_radius "
                f"= {cfg.collision_radius} under collision_response = 'contact' (allowed: (0, "
                f"{cfg.collision_radius})): a drone touching an obstacle is then a collision"
            )
    if cfg is not None:
        _validate_comm(physics, cfg)
    return physics


def make_physics(**overrides) -> Physics:
    """Defaults with ``overrides`` (a number, or a sequence of one value per scenario); validated,
    leaves float32 (scalars, or f32[B])."""
    unknown = set(overrides) - set(PHYSICS_DEFAULTS)
    if unknown:
        raise ValueError(
            f"unknown Physics field(s) {sorted(unknown)}; known: {list(PHYSICS_DEFAULTS)}"
        )
    values = {}
    for name, value in {**PHYSICS_DEFAULTS, **overrides}.items():
        try:
            values[name] = jnp.asarray(np.asarray(value, np.float64), jnp.float32)
        except (TypeError, ValueError):
            raise ValueError(f"Physics.{name} must be a number, got {value!r}") from None
    return validate_physics(Physics(**values))


def default_physics() -> Physics:
    """The defaults (what a rollout given ``physics=None`` flies)."""
    return Physics(**{k: jnp.float32(v) for k, v in PHYSICS_DEFAULTS.items()})


def physics_to_dict(physics: Physics) -> dict:
    """field → float (scalar leaves) or list of floats (batched leaves), as `shown`."""
    return {f.name: shown(getattr(physics, f.name)) for f in dataclasses.fields(Physics)}


def batch_size(physics: Physics) -> int | None:
    """The scenario count of batched leaves (None when every leaf is a scalar)."""
    sizes = {np.shape(x)[0] for x in jax.tree_util.tree_leaves(physics) if np.ndim(x) == 1}
    if len(sizes) > 1:
        raise ValueError(f"Physics leaves batched with different sizes {sorted(sizes)}")
    return sizes.pop() if sizes else None


def broadcast_physics(physics: Physics, batch: int) -> Physics:
    """Every leaf f32[batch] (scalars repeated), for a loop over the scenarios of a batch."""
    n = batch_size(physics)
    if n is not None and n != batch:
        raise ValueError(f"Physics leaves have {n} values; the batch has {batch} scenarios")
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,)), physics)
