"""Contact with obstacles (``Config.collision_response = "contact"``, kinematic drone models).

Each drone is a sphere of radius r = ``Physics.drone_radius`` that cannot enter an obstacle: it
stops at the surface and slides along it. One geometry pass per tick does the work, the pass that
also gives the tick's ``min_obstacle``: `surface` evaluates, for every drone i and primitive k,
the signed distance s_k(x_i) and the outward unit normal n_k (the gradient of s_k, from the
nearest surface point), and keeps the ``NEAREST`` primitives of least s_k. The next tick's
dynamics proposes x; `project` moves it onto

    s_k + n_k · (x - x_old) >= r        for each of those primitives k.

Every primitive is convex, so its signed distance is a convex function and its linearisation at
x_old is a lower bound: s_k(x) >= s_k + n_k · (x - x_old). A point that satisfies the linearised
constraints keeps the sphere out of every primitive. On a plane the bound is exact (a drone pushed
into a wall stops at distance r); on a curved surface the drone stays on the previous tick's
tangent plane, outside by O(step² / curvature radius).

The projection is ``PROJECTION_ROUNDS`` rounds onto the most violated half-space. Each round is
Fejér monotone (it moves x no farther from any feasible point, x_old among them when it was
feasible), so even where the rounds do not reach a feasible point (an acute concave corner) x
stays within one step of x_old and, s_k being 1-Lipschitz, the clearance is at least r minus the
tick's step: a centre enters an obstacle only at a speed above r · nav_hz (4.5 m/s at the
defaults). Two perpendicular faces (a corner) are solved exactly in two rounds. The same bound
says which primitives can bind at all: those with s_k < r + step. Keeping the ``NEAREST`` = 4
therefore loses nothing unless more than 4 primitives lie within r + one step (0.22 m at 2 m/s)
of a drone's centre, and it halves the cost of the contact (bench/contact.py).

The velocity loses its component into every constraint the drone touches after the projection
(n_k · v >= 0, the same rounds), so the motion along the surface is what the dynamics gave.
Everything is where-safe: values and gradients stay finite (a normal is undefined only when a
centre lies exactly on a surface; that constraint is then skipped for one tick).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from goflock_jax import geometry
from goflock_jax.types import World, pytree_dataclass

PROJECTION_ROUNDS = 4
NEAREST = 4  # primitives per drone that the projection considers (module docstring)
_TOUCH_TOLERANCE = 1e-4  # m: a constraint within this of being active is touched
_MIN_NORMAL_LENGTH = 1e-7  # m: below this centre-to-surface distance the normal is undefined


@pytree_dataclass
class Surface:
    """The C = min(NEAREST, K) primitives nearest every drone at ``pos`` f32[M,3], nearest
    first: signed distance ``sd`` f32[M,C] (FAR where masked; ``sd[:, 0]`` is the drone's
    signed distance to the obstacles) and outward unit ``normal`` f32[M,C,3] (zero where masked
    or undefined)."""

    pos: jax.Array
    sd: jax.Array
    normal: jax.Array


def surface(world: World, pos: jax.Array) -> Surface:
    """One pass over every primitive for every drone at pos f32[M,3]."""

    def one(p):
        sd, points = geometry.primitive_distances(world, p)
        _, k = jax.lax.top_k(-sd, min(NEAREST, sd.shape[0]))
        sd, d = sd[k], p - points[k]
        sq = jnp.sum(d * d, axis=-1)
        ok = (sq > _MIN_NORMAL_LENGTH**2) & (sd < 0.5 * geometry.FAR)
        inv = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, sq, 1.0)), 0.0)
        # outside, p - nearest point points out of the obstacle; inside, into it
        sign = jnp.where(sd >= 0, 1.0, -1.0)
        return sd, (sign * inv)[:, None] * d

    sd, normal = jax.vmap(one)(pos)
    return Surface(pos=pos, sd=sd, normal=normal)


def _most_violated_rounds(x, normal, bound, rounds: int):
    """x f32[3] moved toward {n_k · x >= bound_k} by ``rounds`` projections, each onto the most
    violated half-space (normal f32[K,3] unit or zero, bound f32[K])."""
    for _ in range(rounds):
        violation = bound - normal @ x
        k = jnp.argmax(violation)
        x = x + jnp.maximum(violation[k], 0.0) * normal[k]
    return x


def project(before: Surface, pos: jax.Array, vel: jax.Array, radius: float):
    """(pos, vel) f32[M,3] of drones whose dynamics proposed ``pos``/``vel`` from
    ``before.pos``, kept at clearance ``radius`` (m) from every obstacle (module docstring)."""

    def one(x_old, sd, normal, x, v):
        has_normal = jnp.any(normal != 0.0, axis=-1)
        # n_k · x >= r - s_k + n_k · x_old (x itself is kept, unrounded, where nothing binds)
        bound = jnp.where(has_normal, radius - sd + normal @ x_old, -geometry.FAR)
        x = _most_violated_rounds(x, normal, bound, PROJECTION_ROUNDS)
        touching = has_normal & (normal @ x <= bound + _TOUCH_TOLERANCE)
        v_bound = jnp.where(touching, 0.0, -geometry.FAR)
        return x, _most_violated_rounds(v, normal, v_bound, PROJECTION_ROUNDS)

    return jax.vmap(one)(before.pos, before.sd, before.normal, pos, vel)
