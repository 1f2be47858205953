"""Shared test setup: one CPU device per core, as the goflock command has (test_parallel
compares 1 and 2 devices; set before any test runs a JAX computation), and the tiny world
file of the CLI, fault and replay tests."""

import pytest

import goflock_jax
from goflock_jax import world as world_lib

goflock_jax.use_all_cores()


@pytest.fixture(scope="module", autouse=True)
def _free_compiled_programs():
    """Drop every compiled program after each test module: a long suite otherwise keeps
    thousands of XLA executables (and their code mappings) alive in one process, where a
    late compile crashed near the kernel's limit on memory mappings (vm.max_map_count)."""
    yield
    import jax

    jax.clear_caches()


@pytest.fixture(scope="module")
def world_file(tmp_path_factory):
    """A 24 m x 16 m world with one wall and three drones, saved as JSON (its path)."""
    path = tmp_path_factory.mktemp("w") / "tiny.json"
    w = world_lib.make_world(
        boxes=[{"center": [12.0, 0.3, 0.0], "size": [1.0, 4.0, 100.0], "yaw": 0.0}],
        bounds=[[0.0, -8.0, 0.0], [24.0, 8.0, 6.0]],
        starts=[[3.0, -2.0, 3.0], [3.0, 1.0, 3.0], [5.5, 0.0, 3.0]],
        goal=[21.0, 0.0, 3.0],
    )
    world_lib.save_world(w, path)
    return path
