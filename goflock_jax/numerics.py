"""Numeric helpers every stage may import (like MJX's ``math.py``); this module imports no
other module of the package.

Both functions work over the last axis (or ``axis``) and keep values and gradients finite at
the zero vector: a norm is taken as 0 when |x|² ≤ ``TINY``, so ``sqrt`` never sees 0 and its
derivative never divides by 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

TINY = 1e-12  # |x|² at or below which a vector counts as zero (|x| ≤ 1e-6 m)


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm over ``axis`` with a zero (not NaN) gradient at x = 0."""
    sq = jnp.sum(x * x, axis=axis)
    nonzero = sq > TINY
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def safe_unit(x: jax.Array) -> jax.Array:
    """x / |x| over the last axis; the zero vector maps to zero (value and gradient finite)."""
    n = safe_norm(x)
    nonzero = n > 0
    return jnp.where(nonzero[..., None], x / jnp.where(nonzero, n, 1.0)[..., None], 0.0)
