"""The communication model: how each drone's broadcast state reaches the others.

Each drone broadcasts its own estimate (position with its ``pos_noise_std`` noise, velocity)
every I = round(nav_hz / comm_hz) ticks; a broadcast sent at tick s arrives d =
round(comm_delay · nav_hz) ticks later, at every other drone independently with probability
1 - packet_loss; a receiver keeps the last state it got. Receiver i flies on the table
"the flock as i sees it": row i its own current estimate, row j the last state of j it got.

The state (`CommState`) lives in `sim`'s tick carry. The history is a ring buffer of a static
``Config.comm_buffer_ticks`` = C slots: slot n mod C holds every sender's estimate at tick n,
so a delay of d ≤ C - 1 ticks reads slot (n - d) mod C. Before the first arrival a receiver
holds the start state (positions exact, initial velocities). docs/communication.md has the
timing and the proof that the ideal link (I = 1, d = 0, no loss) equals the shared table bit
for bit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from goflock_jax.checks import is_concrete
from goflock_jax.dynamics import resolve_noise
from goflock_jax.params import Config
from goflock_jax.physics import Physics, comm_delay_ticks, comm_interval_ticks, ideal_link
from goflock_jax.types import pytree_dataclass

# fold_in data of a tick's comm key (the tick key is otherwise only split into the pos/vel
# noise keys, so those draws keep their bits)
COMM_KEY_DATA = 2**31 - 1


@pytree_dataclass
class CommState:
    """history_pos f32[C,M,3], history_vel f32[C,M,3]: every sender's broadcast estimate
    (m, m/s) at the last C ticks (slot n mod C: tick n); pos f32[M,M,3], vel f32[M,M,3]:
    [i, j] is the last state of sender j that receiver i got."""

    history_pos: jax.Array
    history_vel: jax.Array
    pos: jax.Array
    vel: jax.Array


def uses_radio(cfg: Config, physics: Physics) -> bool:
    """``Config.comm_model`` resolved: "auto" is "radio" unless physics is concrete with an
    ideal link (`physics.ideal_link`), so a non-default comm field is never ignored."""
    if cfg.comm_model != "auto":
        return cfg.comm_model == "radio"
    return not (is_concrete(physics) and ideal_link(physics, cfg.nav_hz))


def resolve(cfg: Config, physics: Physics) -> Config:
    """cfg with comm_model "ideal" or "radio" (`uses_radio`) and the per-tick noise draws
    resolved (`dynamics.resolve_noise`), for an entry point to pass on as a static argument
    before it traces physics."""
    cfg = resolve_noise(cfg, physics)
    model = "radio" if uses_radio(cfg, physics) else "ideal"
    return cfg if cfg.comm_model == model else dataclasses.replace(cfg, comm_model=model)


def init(pos: jax.Array, vel: jax.Array, capacity: int) -> CommState:
    """Every slot and every receiver's table hold the start state pos, vel f32[M,3]."""
    m = pos.shape[0]
    return CommState(
        history_pos=jnp.broadcast_to(pos, (capacity, m, 3)),
        history_vel=jnp.broadcast_to(vel, (capacity, m, 3)),
        pos=jnp.broadcast_to(pos, (m, m, 3)),
        vel=jnp.broadcast_to(vel, (m, m, 3)),
    )


def push(history: jax.Array, n: jax.Array, value: jax.Array) -> jax.Array:
    """history f32[C,...] with slot n mod C set to value f32[...] (tick n's entry)."""
    return history.at[n % history.shape[0]].set(value)


def read(history: jax.Array, n: jax.Array, delay: jax.Array) -> jax.Array:
    """The entry of tick n - delay, f32[...] (exact for 0 ≤ delay < C, after `push` of n)."""
    return history[(n - delay) % history.shape[0]]


def deliveries(
    n: jax.Array, interval: jax.Array, delay: jax.Array, packet_loss: jax.Array, key, m: int
) -> jax.Array:
    """bool[M,M], [i, j]: receiver i gets sender j's broadcast at tick n (sent at s = n - delay:
    s ≥ 0 a broadcast tick, s mod interval = 0, and not lost; one uniform per pair)."""
    sent = n - delay
    due = (sent >= 0) & (sent % interval == 0)
    lost = jax.random.uniform(key, (m, m)) < packet_loss
    return due & ~lost


def step(
    state: CommState, n: jax.Array, own_pos: jax.Array, own_vel: jax.Array, physics: Physics,
    cfg: Config, key,
) -> tuple[CommState, jax.Array, jax.Array]:  # fmt: skip
    """Tick n: push every drone's estimate own_pos, own_vel f32[M,3] (m, m/s), deliver what
    arrives (`deliveries`). Returns (new state, view_pos f32[M,M,3], view_vel f32[M,M,3]),
    row i the flock as receiver i sees it (its own row its current estimate)."""
    m = own_pos.shape[0]
    interval = comm_interval_ticks(physics.comm_hz, cfg.nav_hz)
    delay = comm_delay_ticks(physics.comm_delay, cfg.nav_hz)
    history_pos = push(state.history_pos, n, own_pos)
    history_vel = push(state.history_vel, n, own_vel)
    got = deliveries(n, interval, delay, physics.packet_loss, key, m)[..., None]
    pos = jnp.where(got, read(history_pos, n, delay)[None], state.pos)
    vel = jnp.where(got, read(history_vel, n, delay)[None], state.vel)
    own = jnp.eye(m, dtype=bool)[..., None]
    view_pos = jnp.where(own, own_pos[None], pos)
    view_vel = jnp.where(own, own_vel[None], vel)
    return CommState(history_pos, history_vel, pos, vel), view_pos, view_vel
