"""Scale-out: one compiled chunk runner sharded over local devices, and multi-process runs.

Local devices. On CPU, the ``goflock`` command asks XLA for one host device per core
(``goflock_jax.use_all_cores``, which library users call themselves); a chunk of scenarios is
split over them with ``jax.shard_map``, so each device runs ``rollout`` over its share
(``sim.over_scenarios``) and stops as soon as *its* scenarios have ended. Every scenario's
computation is independent of the others', so results equal a 1-device run bit for bit
(tested).

Across processes (hosts). ``jax.distributed.initialize`` (explicit coordinator, or the
variables a scheduler such as SLURM sets) gives each process its index I of P; the study's
runs are split by ``run % P == I``, each process writes its own part and process 0 merges the
parts (see `experiment.run_study`). The processes meet at a barrier through JAX's own runtime
(``multihost_utils.sync_global_devices``; CPU collectives over gloo).
"""

from __future__ import annotations

import functools

import jax
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from goflock_jax import comm, metrics, world
from goflock_jax.checks import check_physics
from goflock_jax.params import Config
from goflock_jax.physics import Physics, broadcast_physics, default_physics
from goflock_jax.sim import rollout_scenarios

AXIS = "scenarios"


def local_devices(n: int | None = None) -> list:
    """The first n local devices (all when n is None); a clear error when there are fewer."""
    devices = jax.local_devices()
    if n is None:
        return devices
    if not 1 <= n <= len(devices):
        raise ValueError(
            f"--devices {n}: this process has {len(devices)} local device(s); allowed: "
            f"[1, {len(devices)}] (on CPU set XLA_FLAGS=--xla_force_host_platform_device_count=N "
            "before starting Python for more)"
        )
    return devices[:n]


def padded_chunk(chunk: int, n_devices: int) -> int:
    """Chunk size rounded up to a multiple of the device count."""
    return -(-chunk // n_devices) * n_devices


def chunk_runner(cfg: Config, n_devices: int):
    """``(params, worlds, keys, physics=None) -> (RunMetrics, Trajectory)`` over a leading
    batch axis (size a multiple of n_devices), sharded over the first n_devices local devices;
    each physics leaf a scalar or f32[B] (None: the defaults). One compile per (cfg, shapes),
    communication model and noise draws (`comm.resolve`: the ideal link or the radio, the
    noise sources drawn): the physics values are traced."""

    resolved = set()  # the static Configs flown (comm model and noise draws resolved)

    def compiled(physics):
        static = comm.resolve(cfg, physics)
        resolved.add(static)
        return _compiled_chunk_runner(static, n_devices)

    def run(params, worlds, keys, physics: Physics | None = None):
        physics = default_physics() if physics is None else physics
        check_physics(physics, cfg, np.shape(keys)[0])
        # the same results over fewer padded primitives
        worlds = world.fit_capacity(
            worlds, drop_unused=world.drops_unused_kinds(cfg.perception, cfg.dynamics)
        )
        physics_rows = broadcast_physics(physics, np.shape(keys)[0])
        return compiled(physics)(params, physics_rows, worlds, keys)

    def cache_size():  # compiles so far, every resolved Config
        return sum(_compiled_chunk_runner(c, n_devices)._cache_size() for c in resolved)

    run._cache_size = cache_size
    return run


@functools.lru_cache(maxsize=32)
def _compiled_chunk_runner(cfg: Config, n_devices: int):
    def run_local(params, physics, worlds, keys):
        traj = rollout_scenarios(params, physics, cfg, worlds, keys, batched_params=False)
        return metrics.batch_run_metrics(cfg, traj, worlds.starts, worlds.goal), traj

    if n_devices == 1:
        return jax.jit(run_local)
    mesh = Mesh(np.array(local_devices(n_devices)), (AXIS,))
    # check_vma=False: the per-device body is ordinary single-device code (scans whose carries
    # start from constants), not collective code whose replication JAX needs to track.
    sharded = jax.shard_map(
        run_local, mesh=mesh, in_specs=(P(), P(AXIS), P(AXIS), P(AXIS)), out_specs=P(AXIS),
        check_vma=False,
    )  # fmt: skip
    return jax.jit(sharded)


def initialize_distributed(
    coordinator: str | None, num_processes: int | None, process_id: int | None, auto: bool
) -> None:
    """Join a multi-process run before any computation (no-op without options)."""
    explicit = [coordinator, num_processes, process_id]
    if all(v is None for v in explicit) and not auto:
        return
    if not auto and any(v is None for v in explicit):
        raise ValueError(
            "--coordinator HOST:PORT, --num-processes P and --process-id I go together "
            "(or use --distributed to read them from the cluster scheduler's environment)"
        )
    if num_processes is not None and not (num_processes >= 1 and 0 <= process_id < num_processes):
        raise ValueError(
            f"--process-id {process_id} must be in [0, {num_processes - 1}] for "
            f"--num-processes {num_processes}"
        )
    # Cross-process collectives on CPU (the barrier before merging) go over gloo.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if auto:
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(coordinator, num_processes, process_id)


def barrier(name: str) -> None:
    """Wait until every process of a multi-process run reaches this point."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
