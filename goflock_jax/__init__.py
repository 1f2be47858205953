"""goflock_jax: a JAX-vectorised, differentiable simulator of GO-Flock.

Importing the package changes nothing in the process. Studies shard their scenario batches
over the local devices; on a CPU, XLA shows one device unless asked for more: the ``goflock``
command asks for one per core, and a library user calls :func:`use_all_cores` before JAX runs
anything (or sets ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` themselves). The same
call sets `BATCH_IDENTITY_FLAGS`, without which a batch does not equal its scenarios run one at
a time on a CPU (docs/known.md, "Batch identity").
"""

import os
import platform
import warnings
from importlib import metadata

try:
    __version__ = metadata.version("goflock_jax")  # pyproject.toml is the one source
except metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

_DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"

# XLA's CPU code rounds the same arithmetic differently at another batch width
# (docs/known.md, "Batch identity"): its LLVM backend may fuse a product with the add after it
# into one FMA, and whether it does depends on how the loop vectorizer laid the loop out at that
# width (norms and dot products over f32[..., 3] rows: interleaved loads whose shuffles keep the
# product from fusing, where the scalar code of a narrower batch fuses it); and fusions above a
# size go to the YNNPACK library, whose kernels round their own way. On x86-64 the flags take
# FMA instructions out of XLA's code (its instruction set capped at AVX, which has none: every
# product is rounded, at every width) and turn YNNPACK's fusions off; elsewhere they turn the
# interleaved vectorisation off instead (not measured on such a CPU). Either way a batch equals
# its scenarios run one at a time, bit for bit. The native line of sight follows XLA's choice
# (`native.xla_fuses_multiply_add`).
_X86 = platform.machine().lower() in ("x86_64", "amd64")
BATCH_IDENTITY_FLAGS = (
    "--xla_cpu_max_isa=AVX" if _X86
    else "--xla_backend_extra_options=-enable-interleaved-mem-accesses=false",
    "--xla_cpu_experimental_ynn_fusion_type=",
)  # fmt: skip


def use_all_cores(count: int | None = None) -> int | None:
    """Ask XLA for ``count`` CPU host devices (default: one per core this process may use) and
    for the code generation of `BATCH_IDENTITY_FLAGS`.

    XLA reads its flags when JAX first initialises its backends, so call this before any JAX
    computation. It leaves a device count (or one of those flags) already in ``XLA_FLAGS``
    alone, and does nothing (with a warning) once the backends exist. Returns the count now
    requested, or None when no count was set.
    """
    if count is not None and not (isinstance(count, int) and count >= 1):
        raise ValueError(f"use_all_cores: count = {count!r} must be an integer in [1, inf)")
    flags = os.environ.get("XLA_FLAGS", "")
    wanted = [f for f in BATCH_IDENTITY_FLAGS if f.split("=")[0] not in flags]
    has_count = _DEVICE_COUNT_FLAG[2:] in flags
    if has_count and not wanted:
        return None
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        warnings.warn(
            "goflock_jax.use_all_cores: JAX has already initialised its backends, so the device "
            "count cannot change in this process; call it before running any JAX computation",
            stacklevel=2,
        )
        return None
    if has_count:
        count = None
    else:
        if count is None:
            affinity = getattr(os, "sched_getaffinity", None)
            count = len(affinity(0)) if affinity else os.cpu_count() or 1
        wanted.append(f"{_DEVICE_COUNT_FLAG}={count}")
    os.environ["XLA_FLAGS"] = " ".join([flags, *wanted]).strip()
    return count
