"""Depth-rendering throughput: rays/s for a 100-primitive scene, with and without culling,
vmapped over a batch of cameras; plus the cost of fusing one image into a voxel map.

    python bench/raycast.py [--batch 64] [--repeats 5]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax import occupancy as occ_lib
from goflock_jax import raycast_depth as rd
from goflock_jax.types import World


def forest(rng, nb=30, nc=50, ne=20, extent=30.0) -> World:
    """100 primitives scattered over an extent x extent square (boxes, trunks, foliage)."""
    f32 = np.float32
    xy = lambda n: rng.uniform(-extent / 2, extent / 2, (n, 2))  # noqa: E731
    cz = rng.uniform(1.0, 3.0, (nc,))
    return World(
        box_center=np.c_[xy(nb), rng.uniform(0.5, 2.0, nb)].astype(f32),
        box_size=rng.uniform(0.3, 2.0, (nb, 3)).astype(f32),
        box_yaw=rng.uniform(-np.pi, np.pi, nb).astype(f32),
        box_mask=np.ones(nb, bool),
        cyl_center=xy(nc).astype(f32),
        cyl_radius=rng.uniform(0.1, 0.4, nc).astype(f32),
        cyl_z=np.c_[np.zeros(nc), cz + 2.0].astype(f32),
        cyl_mask=np.ones(nc, bool),
        ell_center=np.c_[xy(ne), rng.uniform(2.0, 4.0, ne)].astype(f32),
        ell_radii=rng.uniform(0.5, 1.5, (ne, 3)).astype(f32),
        ell_mask=np.ones(ne, bool),
        bounds=np.array([[-extent / 2, -extent / 2, 0], [extent / 2, extent / 2, 6]], f32),
        starts=np.zeros((1, 3), f32),
        goal=np.zeros(3, f32),
    )


def timeit(f, *args, repeats):
    jax.block_until_ready(f(*args))  # compile
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    world = forest(rng)
    b = args.batch
    pos = jnp.asarray(np.c_[rng.uniform(-10, 10, (b, 2)), rng.uniform(1, 2, b)], jnp.float32)
    rot = jax.vmap(rd.yaw_pitch_rotation)(jnp.asarray(rng.uniform(-np.pi, np.pi, b)), jnp.zeros(b))
    print(f"device: {jax.devices()[0].device_kind}, batch {b} cameras, 100 primitives")

    images = {}
    for label, k in [("no culling", None), ("nearest 32", 32), ("nearest 16", 16)]:
        cam = rd.Camera(max_primitives=k)
        f = jax.jit(jax.vmap(lambda p, r, cam=cam: rd.render_depth(world, cam, p, r)))
        dt = timeit(f, pos, rot, repeats=args.repeats)
        images[label] = np.asarray(f(pos, rot))
        rays = b * cam.width * cam.height
        print(f"  render {label:11s}: {dt * 1e3:8.2f} ms  {rays / dt / 1e6:7.2f} M rays/s")
    full = images["no culling"]
    for label in ("nearest 32", "nearest 16"):
        same = (images[label] == full) | (np.isinf(images[label]) & np.isinf(full))
        print(f"  pixels changed by culling ({label}): {100 * (1 - same.mean()):.3f} %")

    cam = rd.Camera()
    depth = jnp.asarray(full)
    for shape, cell in [((112, 64, 12), 0.5), ((100, 100, 30), 0.2)]:
        grids = jax.vmap(lambda o, shape=shape, cell=cell: occ_lib.make_grid(shape, cell, o))(
            pos - jnp.asarray(shape, jnp.float32) * cell / 2  # window centred on each drone
        )
        g = jax.jit(jax.vmap(lambda gr, d, p, r: occ_lib.integrate_depth(gr, d, cam, p, r)))
        dt = timeit(g, grids, depth, pos, rot, repeats=args.repeats)
        mib = np.prod(shape) * 4 / 2**20
        print(
            f"  integrate {shape} @ {cell} m ({mib:.2f} MiB/drone): "
            f"{dt * 1e3 / b:.3f} ms per image (batch {b})"
        )


if __name__ == "__main__":
    main()
