"""The navigation tick's per-tick reductions: the same bits as the direct formulas."""

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax import sim
from goflock_jax.numerics import safe_norm


@jax.jit
def _norm_of_each_pair(pos):
    """The direct formula: the smallest of the M² pair norms."""
    d = safe_norm(pos[:, None, :] - pos[None, :, :])
    return jnp.min(jnp.where(jnp.eye(pos.shape[0], dtype=bool), jnp.inf, d))


def test_min_pairwise_distance_is_the_smallest_pair_norm_bit_for_bit():
    rng = np.random.default_rng(0)
    pos = rng.normal(0, 3, (64, 9, 3)).astype(np.float32)
    pos[1, 4] = pos[1, 7]  # coincident drones: 0
    pos[2, 3] = pos[2, 5] + np.float32(1e-7)  # below safe_norm's threshold: 0
    got = np.asarray(jax.jit(jax.vmap(sim.min_pairwise_distance))(pos))
    direct = np.asarray(jax.vmap(_norm_of_each_pair)(pos))
    assert got.tobytes() == direct.tobytes()
    pos64 = pos.astype(np.float64)
    pairs = np.linalg.norm(pos64[:, :, None] - pos64[:, None], axis=-1) + np.where(
        np.eye(9, dtype=bool), np.inf, 0.0)  # fmt: skip
    np.testing.assert_allclose(got, pairs.min(axis=(1, 2)), rtol=1e-6, atol=1e-6)
    assert got[1] == 0.0 and got[2] == 0.0
    assert float(sim.min_pairwise_distance(jnp.zeros((1, 3)))) == np.inf  # no pair
