"""goflock_jax: a JAX-vectorised, differentiable simulator of GO-Flock.

Importing the package changes nothing in the process. Studies shard their scenario batches
over the local devices; on a CPU, XLA shows one device unless asked for more: the ``goflock``
command asks for one per core, and a library user calls :func:`use_all_cores` before JAX runs
anything (or sets ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` themselves).
"""

import os
import warnings
from importlib import metadata

try:
    __version__ = metadata.version("goflock_jax")  # pyproject.toml is the one source
except metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

_DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"


def use_all_cores(count: int | None = None) -> int | None:
    """Ask XLA for ``count`` CPU host devices (default: one per core this process may use).

    XLA reads the flag when JAX first initialises its backends, so call this before any JAX
    computation. It leaves a device count already in ``XLA_FLAGS`` alone, and does nothing
    (with a warning) once the backends exist. Returns the count now requested, or None when
    nothing was set.
    """
    if count is not None and not (isinstance(count, int) and count >= 1):
        raise ValueError(f"use_all_cores: count = {count!r} must be an integer in [1, inf)")
    flags = os.environ.get("XLA_FLAGS", "")
    if _DEVICE_COUNT_FLAG[2:] in flags:
        return None
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        warnings.warn(
            "goflock_jax.use_all_cores: JAX has already initialised its backends, so the device "
            "count cannot change in this process; call it before running any JAX computation",
            stacklevel=2,
        )
        return None
    if count is None:
        affinity = getattr(os, "sched_getaffinity", None)
        count = len(affinity(0)) if affinity else os.cpu_count() or 1
    os.environ["XLA_FLAGS"] = f"{flags} {_DEVICE_COUNT_FLAG}={count}".strip()
    return count
