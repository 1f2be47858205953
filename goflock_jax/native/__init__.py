"""Native CPU kernels of the planner's loops (XLA FFI custom calls compiled on first use).

XLA's CPU code runs the planner's sequential loops as scalar code (~2.3 ns per cell and sweep
step, whatever the slab size). ``wavefront.cc`` (beside this file) runs them in C++, each the
twin of a JAX function with the same float32 operations on the same operands, so the results
are bit for bit those of the pure-JAX path (``tests/test_native.py``): the wavefront sweeps
(:func:`sweep_to_fixed_point`, 2-6x the pure-JAX sweeps in ``bench/wavefront.py``), the path
descent, line of sight, the nearest occupied voxels, the 3 x 3 x 3 dilation and the known map's
rasterisation of boxes and cylinders (:func:`rasterize`, only where XLA's code rounds every
product: it cannot follow XLA's choice of fused multiply-adds in a long formula).

The library is compiled with the system's C++ compiler the first time it is needed (a few
seconds), into ``$GOFLOCK_NATIVE_CACHE`` (default ``~/.cache/goflock_jax``) under a name that
hashes the source, the flags, the jaxlib version, the CPU architecture and the compiler's path
and version, and loaded from there afterwards. On x86-64 Linux it is compiled for several
instruction sets (GCC ``target_clones``: AVX-512, AVX2, baseline), so a cache shared by
different machines stays valid; elsewhere (aarch64, macOS) for the baseline of the
architecture. The line of sight picks its form at run time: 16 samples at a time on AVX-512,
8 on AVX2 with FMA, one at a time elsewhere (`LOS_FORMS`; `line_of_sight_form` runs one form
alone, for the tests); every form samples a segment as XLA's code does, with or without fused
multiply-adds (:func:`xla_fuses_multiply_add`, passed to the kernel as an attribute), so all
give the same bytes. The compiler gets ``$GOFLOCK_NATIVE_TIMEOUT`` seconds (default 300). The first
load is serialised by a lock (threads that need the kernels at once build it once). It is used
only on the CPU backend; ``GOFLOCK_NATIVE=0`` turns it off. Without a compiler, with
``GOFLOCK_NATIVE=0``, or if the build fails or times out, a warning says why once and the
pure-JAX path runs (same numbers, slower).

Which path runs is decided once per study or rollout from ``Config.kernels`` (:func:`resolve`:
"auto" is "native" where the library loads and the backend is the CPU, else "xla"; "native"
where it cannot load is an error) and passed to the primitives as their ``kernels`` argument.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import pathlib
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax.numerics import TINY
from goflock_jax.params import KERNELS

SOURCE = pathlib.Path(__file__).with_name("wavefront.cc")
# FFI target name -> symbol of its handler in the library
TARGETS = {
    "goflock_sweep_to_fixed_point": "GoflockSweepToFixedPoint",
    "goflock_descend_path": "GoflockDescendPath",
    "goflock_descend_path_steps": "GoflockDescendPathSteps",
    "goflock_descent_steps": "GoflockDescentSteps",
    "goflock_dilate_cube3": "GoflockDilateCube3",
    "goflock_first_hidden": "GoflockFirstHidden",
    "goflock_first_hidden_clear": "GoflockFirstHiddenClear",
    "goflock_clearance": "GoflockClearance",
    "goflock_nearest_voxels": "GoflockNearestVoxels",
    "goflock_rasterize": "GoflockRasterize",
    "goflock_nearest_sample": "GoflockNearestSample",
    "goflock_flock_neighbours": "GoflockFlockNeighbours",
}
# -fno-trapping-math lets conditional float selects vectorise (it changes no value; the
# contraction of products into FMAs, which would, stays off)
FLAGS = (
    "-O3", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math", "-std=c++17", "-shared",
    "-fPIC", "-w",
)  # fmt: skip
DEFAULT_TIMEOUT_S = 300.0
_FALLBACK = "the planner runs in pure JAX (same results, slower)"


def build_flags(machine: str | None = None, system: str | None = None) -> tuple[str, ...]:
    """The compiler flags on this CPU architecture and OS: ``target_clones`` (several
    instruction sets in one library) needs x86-64 and an ELF loader with ifuncs (Linux)."""
    machine = (machine or platform.machine()).lower()
    system = system or sys.platform
    clones = machine in ("x86_64", "amd64") and system.startswith("linux")
    return FLAGS + (("-DGOFLOCK_TARGET_CLONES",) if clones else ())


def _timeout_s() -> float:
    text = os.environ.get("GOFLOCK_NATIVE_TIMEOUT", "")
    try:
        value = float(text) if text else DEFAULT_TIMEOUT_S
    except ValueError:
        value = -1.0
    if not value > 0:
        raise RuntimeError(f"GOFLOCK_NATIVE_TIMEOUT = {text!r} must be a number of seconds > 0")
    return value


def _run(cmd: list[str], timeout: float) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise RuntimeError(
            f"{cmd[0]} did not finish within {timeout:g} s (GOFLOCK_NATIVE_TIMEOUT)"
        ) from None


def compiler_version(compiler: str, timeout: float) -> str:
    """First line of ``compiler --version`` (part of the cache key)."""
    done = _run([compiler, "--version"], timeout)
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"{compiler} --version failed: {done.stderr.strip()[-500:]}")
    return lines[0]


def _cache_dir() -> pathlib.Path:
    root = os.environ.get("GOFLOCK_NATIVE_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "goflock_jax"
    )
    return pathlib.Path(root)


def _build(compiler: str) -> pathlib.Path:
    """Compile (or find) the shared library; returns its path. Raises on a failed build."""
    import jaxlib

    include = jax.ffi.include_dir()
    timeout = _timeout_s()
    flags = build_flags()
    identity = [
        " ".join(flags), jaxlib.__version__, platform.machine(), sys.platform, compiler,
        compiler_version(compiler, timeout),
    ]  # fmt: skip
    key = hashlib.sha256(SOURCE.read_bytes() + "\n".join(identity).encode()).hexdigest()[:16]
    lib = _cache_dir() / f"libgoflock_wavefront_{key}.so"
    if lib.exists():
        return lib
    lib.parent.mkdir(parents=True, exist_ok=True)
    # Build into a temporary file and rename: concurrent first uses never see half a library.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=lib.parent)
    os.close(fd)
    try:
        cmd = [compiler, *flags, "-isystem", include, str(SOURCE), "-o", tmp]
        done = _run(cmd, timeout)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return lib


_LOAD_LOCK = threading.Lock()
_loaded: bool | None = None  # None until the first _load()
_library: ctypes.CDLL | None = None  # the loaded library (after a successful _load())
_why_not = ""  # why the kernels did not load (after a failed _load())


def _load() -> bool:
    """Build, load and register the kernels once per process (thread-safe); False (with a
    warning saying why) if not."""
    global _loaded
    if _loaded is None:
        with _LOAD_LOCK:
            if _loaded is None:
                _loaded = _build_and_register()
    return _loaded


def _build_and_register() -> bool:
    global _why_not, _library
    if os.environ.get("GOFLOCK_NATIVE", "1") == "0":
        _why_not = "GOFLOCK_NATIVE=0"
    elif not (compiler := os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")):
        _why_not = "no C++ compiler found (set CXX)"
    else:
        try:
            handle = ctypes.cdll.LoadLibrary(str(_build(compiler)))
            for target, symbol in TARGETS.items():
                capsule = jax.ffi.pycapsule(getattr(handle, symbol))
                jax.ffi.register_ffi_target(target, capsule, platform="cpu")
            _library = handle
            return True
        except Exception as err:  # any build or load failure: fall back, say why
            _why_not = f"kernel unavailable ({err})"
    warnings.warn(f"goflock_jax.native: {_why_not}; {_FALLBACK}", stacklevel=4)
    return False


def available() -> bool:
    """The native planner kernel is usable for computations on the default (CPU) backend."""
    return jax.default_backend() == "cpu" and _load()


def resolve(kernels: str) -> str:
    """The kernels that run for ``Config.kernels``: "native" or "xla" ("auto": native where
    :func:`available`, else xla). Raises ValueError for "native" where the library cannot be
    used (naming why) and for an unknown name."""
    if kernels not in KERNELS:
        raise ValueError(f"kernels {kernels!r}; allowed: {list(KERNELS)}")
    if kernels == "xla":
        return "xla"
    if available():
        return "native"
    if kernels == "auto":
        return "xla"
    why = _why_not if jax.default_backend() == "cpu" else f"backend {jax.default_backend()!r}"
    raise ValueError(
        f"kernels = 'native', but the native kernels cannot run here ({why}); they run on "
        "the CPU backend only: use kernels = 'auto' or 'xla'"
    )


def use_native(kernels: str) -> bool:
    """Whether a primitive given ``kernels`` (resolved, or "auto") runs the native kernel."""
    return resolve(kernels) == "native"


def _constant(*xs):
    """float32 inputs of a kernel, gradient stopped: the kernels' outputs are indices, flags or
    a distance field that the callers already treat as constant (an FFI call has no JVP)."""
    return tuple(jax.lax.stop_gradient(jnp.asarray(x, jnp.float32)) for x in xs)


# vmap of the path descent and line of sight: an input that the vmap does not batch (the
# known map, shared by every drone of a scenario) gets a size-1 axis that the kernel
# broadcasts, instead of one copy per drone ("broadcast_all" copied 9 x the distance field
# per perception update of a 9-drone flock).
_SHARED = "expand_dims"


def _require():
    if not _load():
        raise RuntimeError("goflock_jax.native: the kernels are unavailable (see the warning)")


def sweep_to_fixed_point(free, seed, init, max_rounds: int, check_init):
    """Native twin of ``grid_astar.sweep_to_fixed_point`` (same contract and results).

    free bool[...,X,Y,Z], seed/init f32[...,X,Y,Z], check_init bool or bool[...]; leading
    dims are a batch. Returns (dist f32[...,X,Y,Z], converged bool[...], rounds int32[...]).
    """
    free = jnp.asarray(free, bool)
    seed, init = _constant(seed, init)
    if free.ndim < 3:
        raise ValueError(f"sweep_to_fixed_point: free must be [..., X, Y, Z], got {free.shape}")
    if seed.shape != free.shape or init.shape != free.shape:
        raise ValueError(
            f"sweep_to_fixed_point: seed {seed.shape} and init {init.shape} must have free's "
            f"shape {free.shape}"
        )
    _require()
    batch = free.shape[:-3]
    call = jax.ffi.ffi_call(
        "goflock_sweep_to_fixed_point",
        (
            jax.ShapeDtypeStruct(free.shape, jnp.float32),
            jax.ShapeDtypeStruct(batch, jnp.bool_),
            jax.ShapeDtypeStruct(batch, jnp.int32),
        ),
        vmap_method="broadcast_all",
    )
    return call(
        free,
        seed,
        init,
        jnp.broadcast_to(jnp.asarray(check_init, bool), batch),
        max_rounds=np.int32(max_rounds),
    )


def _grid_kernel(target: str, what: str, grid, dtype, **attrs):
    """A kernel from a grid [..., X, Y, Z] (leading dims a batch) to one of the same shape and
    ``dtype``; ``what`` names the input in the error raised for a wrong rank."""
    if grid.ndim < 3:
        raise ValueError(f"{what} must be [..., X, Y, Z], got {grid.shape}")
    _require()
    out = jax.ShapeDtypeStruct(grid.shape, dtype)
    return jax.ffi.ffi_call(target, out, vmap_method="broadcast_all")(grid, **attrs)


def descend_path(dist, start, n_steps: int, steps=None):
    """Native twin of ``grid_astar.descend_path`` (same contract and results): dist
    f32[...,X,Y,Z], start int32[...,3] -> path int32[...,n_steps+1,3]. ``steps`` (optional)
    uint8[...,X,Y,Z], :func:`descent_steps` of dist: each cell's step looked up, not chosen."""
    (dist,) = _constant(dist)
    start = jnp.asarray(start, jnp.int32)
    if dist.ndim < 3 or start.shape != (*dist.shape[:-3], 3):
        raise ValueError(
            f"descend_path: dist must be [..., X, Y, Z] and start [..., 3] with the same leading "
            f"dims, got {dist.shape} and {start.shape}"
        )
    if n_steps < 1:
        raise ValueError(f"descend_path: n_steps must be >= 1, got {n_steps}")
    if steps is not None and (steps.shape != dist.shape or steps.dtype != jnp.uint8):
        raise ValueError(
            f"descend_path: steps must be uint8 of dist's shape {dist.shape}, got "
            f"{steps.dtype}{list(steps.shape)}"
        )
    _require()
    name = "goflock_descend_path" if steps is None else "goflock_descend_path_steps"
    call = jax.ffi.ffi_call(
        name, jax.ShapeDtypeStruct((*dist.shape[:-3], n_steps + 1, 3), jnp.int32),
        vmap_method=_SHARED,
    )  # fmt: skip
    return call(dist, start) if steps is None else call(dist, steps, start)


def descent_steps(dist):
    """Native twin of ``grid_astar.descent_steps``: uint8[..., X, Y, Z], each cell's step of
    the descent down dist f32[..., X, Y, Z] (leading dims a batch)."""
    (dist,) = _constant(dist)
    return _grid_kernel("goflock_descent_steps", "descent_steps: dist", dist, jnp.uint8)


def dilate_cube3(occ):
    """Native twin of ``depth_perception._dilate_cube3``: bool[...,X,Y,Z] dilated by the
    3 x 3 x 3 cube (outside the grid False)."""
    occ = jnp.asarray(occ, bool)
    return _grid_kernel("goflock_dilate_cube3", "dilate_cube3: occ", occ, jnp.bool_)


def first_hidden(free, agent, targets, skip, t, n_test, clearance=None):
    """Index int32[] of the first of ``targets[:n_test]`` not in line of sight of ``agent``,
    ``len(targets)`` if all are: ``grid_astar.line_of_sight(free, agent, targets[i],
    len(t), skip[i])`` tested in order. free bool[X,Y,Z], agent f32[3], targets f32[n,3],
    skip f32[n], t f32[S] (the sample fractions, ``jnp.linspace(0, 1, S)``), n_test int32[].
    ``clearance`` (optional) uint8[X,Y,Z], :func:`clearance` of ``free``: the segments are
    walked by it, jumping over samples proven free (the same result, fewer samples)."""
    free = jnp.asarray(free, bool)
    agent, targets, skip, t = _constant(agent, targets, skip, t)
    if free.ndim != 3 or agent.shape != (3,) or targets.ndim != 2 or targets.shape[1] != 3:
        raise ValueError(
            f"first_hidden: free [X, Y, Z], agent [3], targets [n, 3], got {free.shape}, "
            f"{agent.shape}, {targets.shape}"
        )
    if skip.shape != targets.shape[:1] or t.ndim != 1:
        raise ValueError(f"first_hidden: skip [n] and t [S], got {skip.shape}, {t.shape}")
    if clearance is not None and (clearance.shape != free.shape or clearance.dtype != jnp.uint8):
        raise ValueError(
            f"first_hidden: clearance must be uint8 of free's shape {free.shape}, got "
            f"{clearance.dtype}{list(clearance.shape)}"
        )
    _require()
    name = "goflock_first_hidden" if clearance is None else "goflock_first_hidden_clear"
    call = jax.ffi.ffi_call(name, jax.ShapeDtypeStruct((), jnp.int32), vmap_method=_SHARED)
    fused = np.int32(xla_fuses_multiply_add())
    grids = (free,) if clearance is None else (free, clearance)
    return call(*grids, agent, targets, skip, t, jnp.asarray(n_test, jnp.int32), fused=fused)


CLEARANCE_CAP = 15  # cells: clearances are clipped here (a jump of the walk is at most 14 cells)


def clearance(free, cap: int = CLEARANCE_CAP):
    """Native twin of ``grid_astar.chessboard_clearance``: uint8[..., X, Y, Z], per cell the
    Chebyshev distance in cells to the nearest non-free cell, at most ``cap`` (1..255), 0 on
    non-free cells. free bool[..., X, Y, Z]; leading dims are a batch."""
    if not 1 <= int(cap) <= 255:
        raise ValueError(f"clearance: cap must be in 1..255, got {cap}")
    free = jnp.asarray(free, bool)
    return _grid_kernel("goflock_clearance", "clearance: free", free, jnp.uint8, cap=np.int32(cap))


_fuses: bool | None = None


def xla_fuses_multiply_add() -> bool:
    """Whether XLA's CPU code computes ``a + t * b`` (float32) as one fused multiply-add in
    this process: it does where its code may use FMA instructions (the CPU has them and the XLA
    flags allow them; `goflock_jax.BATCH_IDENTITY_FLAGS` do not on x86-64). The line-of-sight
    kernel samples its segments the same way, so it equals `grid_astar.line_of_sight`.
    Measured once, on a value whose product is not a float32: (1 + 2^-12)^2 - 1 is
    2^-11 + 2^-24 fused and 2^-11 rounded first."""
    global _fuses
    if _fuses is None:
        cpu = jax.local_devices(backend="cpu")[0]  # this process's own, also under multi-process
        x = np.float32(1 + 2**-12)
        with jax.ensure_compile_time_eval():
            args = [jax.device_put(v, cpu) for v in (np.float32(-1), x, x)]
            got = jax.jit(lambda a, t, b: a + t * b)(*args)
        _fuses = bool(np.asarray(got) != np.float32(2**-11))
    return _fuses


LOS_FORMS = ("scalar", "avx2", "avx512")  # the kernel's line-of-sight forms, by its enum


def line_of_sight_form(
    form: str, free, agents, targets, skip, t, fused: bool | None = None
) -> np.ndarray | None:
    """One line-of-sight form of the kernel on its own (tests: `first_hidden` runs the best
    form the CPU has, so each form is checked where it can run): visible bool[n] of the segments
    agents[i] -> targets[i] (cell coordinates f32[n,3]) with skip f32[n] and sample fractions
    t f32[S], each sample a fused multiply-add or not (``fused``; default: as XLA's code,
    `xla_fuses_multiply_add`); None where this CPU cannot run ``form`` (one of `LOS_FORMS`)."""
    if form not in LOS_FORMS:
        raise ValueError(f"line_of_sight_form: form {form!r}; allowed: {list(LOS_FORMS)}")
    _require()
    free = np.ascontiguousarray(free, np.uint8)
    agents, targets = (np.ascontiguousarray(x, np.float32) for x in (agents, targets))
    skip, t = np.ascontiguousarray(skip, np.float32), np.ascontiguousarray(t, np.float32)
    if free.ndim != 3 or agents.shape != targets.shape or agents.shape[1:] != (3,):
        raise ValueError(f"line_of_sight_form: free [X, Y, Z], agents and targets [n, 3], got "
                         f"{free.shape}, {agents.shape}, {targets.shape}")  # fmt: skip
    if skip.shape != agents.shape[:1] or t.ndim != 1:
        raise ValueError(f"line_of_sight_form: skip [n] and t [S], got {skip.shape}, {t.shape}")
    visible = np.zeros(len(agents), np.uint8)
    ptr = lambda x: x.ctypes.data_as(ctypes.c_void_p)  # noqa: E731
    fn = _library.GoflockLineOfSightForm
    fn.restype = ctypes.c_int32
    i64 = ctypes.c_int64
    fused = xla_fuses_multiply_add() if fused is None else bool(fused)
    status = fn(
        ctypes.c_int32(LOS_FORMS.index(form)), ctypes.c_int32(fused), ptr(free),
        *map(i64, free.shape), ptr(agents), ptr(targets), ptr(skip), i64(len(agents)), ptr(t),
        i64(len(t)), ptr(visible),
    )  # fmt: skip
    return None if status != 0 else visible.astype(bool)


def line_of_sight_walked(free, agents, targets, skip, t, fused: bool | None = None) -> np.ndarray:
    """The kernel's line of sight walked by the :func:`clearance` of ``free`` on its own (tests):
    visible bool[n], arguments as :func:`line_of_sight_form`'s; t must be ascending (the kernel
    falls back to the sample-by-sample forms otherwise)."""
    _require()
    free = np.ascontiguousarray(free, np.uint8)
    clear = np.ascontiguousarray(jax.jit(clearance)(free.astype(bool)), np.uint8)
    agents, targets = (np.ascontiguousarray(x, np.float32) for x in (agents, targets))
    skip, t = np.ascontiguousarray(skip, np.float32), np.ascontiguousarray(t, np.float32)
    if free.ndim != 3 or agents.shape != targets.shape or agents.shape[1:] != (3,):
        raise ValueError(f"line_of_sight_walked: free [X, Y, Z], agents and targets [n, 3], got "
                         f"{free.shape}, {agents.shape}, {targets.shape}")  # fmt: skip
    if skip.shape != agents.shape[:1] or t.ndim != 1 or np.any(np.diff(t) < 0):
        raise ValueError(f"line_of_sight_walked: skip [n] and t [S] ascending, got {skip.shape}, "
                         f"{t.shape}")  # fmt: skip
    visible = np.zeros(len(agents), np.uint8)
    ptr = lambda x: x.ctypes.data_as(ctypes.c_void_p)  # noqa: E731
    i64 = ctypes.c_int64
    fused = xla_fuses_multiply_add() if fused is None else bool(fused)
    _library.GoflockLineOfSightClear(
        ctypes.c_int32(fused), ptr(free), ptr(clear), *map(i64, free.shape), ptr(agents),
        ptr(targets), ptr(skip), i64(len(agents)), ptr(t), i64(len(t)), ptr(visible),
    )  # fmt: skip
    return visible.astype(bool)


def nearest_voxels(occ, gx, gy, gz):
    """Native twin of ``occupancy._nearest_voxels`` from its per-axis terms: occ bool[X,Y,Z],
    gx f32[X,n], gy f32[Y,n], gz f32[Z,n] (squared distances of each slab to each of n query
    points) -> (v_first, v_any) int32[] flat indices (first on ties, 0 if nothing occupied)."""
    occ = jnp.asarray(occ, bool)
    gx, gy, gz = _constant(gx, gy, gz)
    n = gx.shape[-1]
    if occ.ndim != 3 or tuple(x.shape for x in (gx, gy, gz)) != tuple((s, n) for s in occ.shape):
        raise ValueError(
            f"nearest_voxels: occ [X, Y, Z] and terms [X, n], [Y, n], [Z, n], got {occ.shape}, "
            f"{gx.shape}, {gy.shape}, {gz.shape}"
        )
    _require()
    out = jax.ShapeDtypeStruct((), jnp.int32)
    call = jax.ffi.ffi_call("goflock_nearest_voxels", (out, out), vmap_method="broadcast_all")
    return call(occ, gx, gy, gz)


def _packed_primitives(box, box_valid, cyl, cyl_valid) -> bool:
    """Boxes [..., NB, 8] and cylinders [..., NC, 5] packed for the kernels, with their masks."""
    return (
        box.shape[-1:] == (8,)
        and cyl.shape[-1:] == (5,)
        and box_valid.shape == box.shape[:-1]
        and cyl_valid.shape == cyl.shape[:-1]
    )


def rasterize(origin, box, box_valid, cyl, cyl_valid, cell, inflate, shape, far: float):
    """Native twin of ``geometry.rasterize`` over every primitive of a world of boxes and
    cylinders, for programs whose XLA code does not fuse multiply-adds (the kernel rounds every
    product; ``geometry.rasterize`` decides). origin f32[..., 3]; box f32[..., NB, 8] (centre,
    cos and sin of the yaw, half size), box_valid bool[..., NB]; cyl f32[..., NC, 5] (centre
    xy, radius, z centre, half height), cyl_valid bool[..., NC]; cell, inflate f32[...] (m);
    shape (X, Y, Z), static; far (m), the distance of a padding slot (``geometry.FAR``).
    Returns occupied bool[..., X, Y, Z]."""
    origin, box, cyl = _constant(origin, box, cyl)
    box_valid, cyl_valid = jnp.asarray(box_valid, bool), jnp.asarray(cyl_valid, bool)
    batch = origin.shape[:-1]
    if (
        origin.shape[-1:] != (3,)
        or box.shape[:-2] != batch
        or cyl.shape[:-2] != batch
        or not _packed_primitives(box, box_valid, cyl, cyl_valid)
    ):
        raise ValueError(
            f"rasterize: origin [..., 3], box [..., NB, 8], box_valid [..., NB], cyl [..., NC, 5], "
            f"cyl_valid [..., NC] with the same leading dims, got {origin.shape}, {box.shape}, "
            f"{box_valid.shape}, {cyl.shape}, {cyl_valid.shape}"
        )  # fmt: skip
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"rasterize: shape must be 3 positive cell counts, got {shape}")
    cell_inflate = jnp.stack(jnp.broadcast_arrays(*_constant(cell, inflate)), -1)
    cell_inflate = jnp.broadcast_to(cell_inflate, (*batch, 2))
    _require()
    call = jax.ffi.ffi_call(
        "goflock_rasterize", jax.ShapeDtypeStruct((*batch, *map(int, shape)), jnp.bool_),
        vmap_method="broadcast_all",
    )  # fmt: skip
    return call(
        origin,
        box,
        box_valid,
        cyl,
        cyl_valid,
        cell_inflate,
        far=np.float32(far),
        tiny=np.float32(TINY),
    )


def nearest_sample(points, box, box_valid, cyl, cyl_valid, far: float):
    """Native twin of ``d = vmap(geometry.signed_distance)(points); (argmin(d), min(d))`` for
    ``points`` f32[..., S, 3] in a world of boxes and cylinders (packed as for
    :func:`rasterize`; their leading dims broadcast against the points'), for programs whose
    XLA code does not fuse multiply-adds (as :func:`rasterize`). Fast where the points are
    samples of a segment: the primitives are visited nearest the segment first, and those that
    cannot be nearer than the least distance found are skipped. Returns (index int32[...],
    distance f32[...])."""
    points, box, cyl = _constant(points, box, cyl)
    box_valid, cyl_valid = jnp.asarray(box_valid, bool), jnp.asarray(cyl_valid, bool)
    if (
        points.ndim < 2
        or points.shape[-1] != 3
        or points.shape[-2] < 1
        or not _packed_primitives(box, box_valid, cyl, cyl_valid)
    ):
        raise ValueError(
            f"nearest_sample: points [..., S >= 1, 3], box [..., NB, 8], box_valid [..., NB], "
            f"cyl [..., NC, 5], cyl_valid [..., NC], got {points.shape}, {box.shape}, "
            f"{box_valid.shape}, {cyl.shape}, {cyl_valid.shape}"
        )  # fmt: skip
    _require()
    batch = points.shape[:-2]
    call = jax.ffi.ffi_call(
        "goflock_nearest_sample",
        (jax.ShapeDtypeStruct(batch, jnp.int32), jax.ShapeDtypeStruct(batch, jnp.float32)),
        vmap_method=_SHARED,
    )
    return call(points, box, box_valid, cyl, cyl_valid, far=np.float32(far), tiny=np.float32(TINY))


def flock_neighbours(pos, k: int):
    """Native twin of ``apf.flock_neighbours`` (the same indices for positions without NaN):
    int32[..., M, k], row i the k agents nearest agent i of pos f32[..., M, 3] (leading dims a
    batch), nearest first, ties to the lower index."""
    (pos,) = _constant(pos)
    if pos.ndim < 2 or pos.shape[-1] != 3:
        raise ValueError(f"flock_neighbours: pos must be [..., M, 3], got {pos.shape}")
    if not (isinstance(k, int) and 0 <= k < pos.shape[-2]):
        raise ValueError(f"flock_neighbours: k = {k!r} must be an integer in [0, {pos.shape[-2]})")
    _require()
    out = jax.ShapeDtypeStruct((*pos.shape[:-1], k), jnp.int32)
    return jax.ffi.ffi_call("goflock_flock_neighbours", out, vmap_method="broadcast_all")(
        pos, k=np.int32(k)
    )
