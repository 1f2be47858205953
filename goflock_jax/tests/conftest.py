"""The tests see one CPU device per core, as the goflock command does (test_parallel compares
1 and 2 devices); set before any test runs a JAX computation."""

import goflock_jax

goflock_jax.use_all_cores()
