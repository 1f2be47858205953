"""Benchmark the wavefront planner: native kernel vs pure-JAX slab sweeps vs plain Jacobi.

Prints plans/s for vmapped batches of 1 and 64 on random-clutter grids of the local-window size
(40x40x16) and the known-map size (96x64x12), for the slab sweeps as the native C++ kernel
(``goflock_jax.native``, what ``grid_astar`` runs on the CPU) and in pure JAX, and a plain
26-shift Jacobi reference, in the same run, with their ratios. Single core by default
(``--threads N`` to change), so the figures are comparable with the prototype's (Jacobi ~120,
sweeps ~400 plans/s on 40x40x16, batch 1). Each figure is the best of ``--reps`` timed calls
after a warm-up.

    python bench/wavefront.py [--threads 1] [--reps 5] [--batches 1,64]
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def _parse():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="CPU threads for XLA (0 = default)")
    ap.add_argument("--reps", type=int, default=5, help="timed calls per configuration")
    ap.add_argument("--batches", default="1,64", help="comma-separated vmapped batch sizes")
    ap.add_argument("--shapes", default="40x40x16,96x64x12", help="comma-separated XxYxZ grids")
    ap.add_argument("--density", type=float, default=0.2, help="target occupied fraction")
    ap.add_argument("--no-jacobi", action="store_true", help="skip the Jacobi reference")
    return ap.parse_args()


def clutter(rng, shape, density):
    """Random axis-aligned boxes (2-6 cells wide, full or partial height) until ~density full."""
    import numpy as np

    occ = np.zeros(shape, bool)
    nx, ny, nz = shape
    while occ.mean() < density:
        w = rng.integers(2, 7, size=2)
        x, y = rng.integers(0, nx - 1), rng.integers(0, ny - 1)
        h = nz if rng.random() < 0.6 else rng.integers(1, nz + 1)
        z0 = 0 if h == nz else rng.integers(0, nz - h + 1)
        occ[x : x + w[0], y : y + w[1], z0 : z0 + h] = True
    return ~occ


def main():
    args = _parse()
    if args.threads > 0:
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = (
            f"{flags} --xla_cpu_multi_thread_eigen=false"
            f" intra_op_parallelism_threads={args.threads}"
        )
        if args.threads == 1 and hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    import jax
    import jax.numpy as jnp
    import numpy as np

    from goflock_jax import grid_astar, native

    def make_batch(shape, b, seed):
        rng = np.random.default_rng(seed)
        frees, seeds = [], []
        for _ in range(b):
            free = clutter(rng, shape, args.density)
            # Goal: a free cell near one corner (long paths, worst case for Jacobi).
            gx, gy = rng.integers(0, 3), rng.integers(0, 3)
            gz = rng.integers(0, shape[2])
            free[gx, gy, gz] = True
            seed = np.full(shape, np.inf, np.float32)
            seed[gx, gy, gz] = 0.0
            frees.append(free)
            seeds.append(seed)
        return jnp.asarray(np.stack(frees)), jnp.asarray(np.stack(seeds))

    def jax_sweeps(f, s):  # the pure-JAX slab sweeps (what runs without the native kernel)
        free = f | jnp.isfinite(s)
        d, conv, rounds = grid_astar._sweep_to_fixed_point_xla(
            free, s, jnp.full(f.shape, jnp.inf), 32, False
        )
        return grid_astar.WavefrontResult(dist=d, converged=conv, rounds=rounds)

    solvers = {}
    if native.available():
        solvers["native"] = lambda f, s: grid_astar.wavefront_from_seeds(f, s, 32)
    solvers["sweeps"] = jax_sweeps
    if not args.no_jacobi:
        solvers["jacobi"] = lambda f, s: grid_astar.wavefront_jacobi(f, s, 1024)

    print(f"jax {jax.__version__}, device {jax.devices()[0]}, threads={args.threads or 'default'}")
    for shape_s in args.shapes.split(","):
        shape = tuple(int(v) for v in shape_s.split("x"))
        for b in (int(v) for v in args.batches.split(",")):
            free, seed = make_batch(shape, b, seed=b)
            rates = {}
            dists = {}
            for name, fn in solvers.items():
                f = jax.jit(jax.vmap(fn))
                out = jax.block_until_ready(f(free, seed))  # compile + warm-up
                times = []
                for _ in range(args.reps):
                    t0 = time.perf_counter()
                    out = jax.block_until_ready(f(free, seed))
                    times.append(time.perf_counter() - t0)
                dt = min(times)  # best of reps: the machine may be shared
                rates[name] = b / dt
                dists[name] = np.asarray(out.dist)
                rounds = np.asarray(out.rounds)
                print(
                    f"{shape_s:>10} batch {b:>3} {name:>6}: {rates[name]:9.1f} plans/s "
                    f"({dt * 1e3:8.2f} ms/call, rounds mean {rounds.mean():.1f} max {rounds.max()},"
                    f" converged {bool(np.all(np.asarray(out.converged)))})"
                )
                sys.stdout.flush()
            if "native" in rates:
                same = np.array_equal(dists["native"], dists["sweeps"])
                print(
                    f"{shape_s:>10} batch {b:>3}  ratio native/sweeps = "
                    f"{rates['native'] / rates['sweeps']:.2f}x (bit-equal distances: {same})"
                )
            if "jacobi" in rates:
                same = np.allclose(dists["sweeps"], dists["jacobi"], rtol=1e-5, atol=0)
                print(
                    f"{shape_s:>10} batch {b:>3}  ratio sweeps/jacobi = "
                    f"{rates['sweeps'] / rates['jacobi']:.2f}x (same distances: {same})"
                )


if __name__ == "__main__":
    main()
