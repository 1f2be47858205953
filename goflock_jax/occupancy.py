"""Per-drone voxel occupancy map built from depth images, inflation and nearest-obstacle queries.

The map
-------
``VoxelGrid`` holds float32 LOG-ODDS of occupancy over a window of fixed shape (X, Y, Z) (static:
changing it recompiles) whose min corner is ``origin`` (traced) and whose voxels are cubes of
edge ``cell`` (static). Voxel (i, j, k) covers ``origin + [i, j, k] * cell`` to
``origin + [i+1, j+1, k+1] * cell``. 0 = unknown (p = 0.5), > 0 occupied evidence, < 0 free.
The caller positions the window: fixed over the world's bounds, or moved with the drone
(``recenter`` shifts the contents by whole cells). Points outside the window are dropped.

Memory per drone: 4 bytes per voxel for the map, e.g. the default planner grid
112 x 64 x 12 = 86 016 voxels = 336 KiB (at 0.5 m: 56 m x 32 m x 6 m); 200 x 200 x 60 at 0.1 m
= 9.2 MiB. ``integrate_depth`` needs two transient int32 count arrays of the same size.

``integrate_depth``'s update (OctoMap's rule, each voxel updated at most once per image): a
voxel containing at least one valid endpoint gets ``+l_hit``; otherwise a voxel containing at
least one free-space sample gets ``l_miss`` (negative); the result is clamped to
``[l_min, l_max]``. Free space is carved by sampling each valid ray from the camera at steps of
``step`` (<= half a cell by default) up to ``free_margin`` (default one cell) before its
endpoint. The simulator's depth perception does not run this ray sampling: it marks hits the
same way but carves free space projectively (``depth_perception.integrate_projective``: a voxel
whose centre projects onto a valid pixel more than a cell in front of its depth gets the miss);
``integrate_depth`` is the ray-marching form, kept for tests and ``bench/raycast.py``.

Invalid pixels (+inf: nothing in range, closer than ``near``, dropout) carve NOTHING and add no
hit, so they never produce occupied voxels and never erase obstacles (a pixel closer than
``near`` is +inf and would otherwise clear the obstacle right in front of the camera).
Unknown voxels are treated as free for planning: ``occupied`` is ``log_odds > threshold`` with
threshold 0 by default.

Queries work on a boolean occupancy array (usually ``inflate(occupied(grid), delta, cell)``) and
are brute force over the window (cost = number of voxels, no data-dependent shapes), or with
``max_columns`` over the (x, y) columns that hold an occupied voxel when there are at most that
many (the same answer; a ``lax.cond`` picks, so it pays outside ``vmap``). With
``surface=True`` (default) an occupied voxel is its cube and distances are exact distances to the
union of occupied cubes (0 inside one); with ``surface=False`` voxels are their centre points.
When nothing is occupied the returned point is ``FAR`` metres away along +x and the distance is
``FAR``, so that repulsion terms vanish.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax import native
from goflock_jax import raycast_depth as rd
from goflock_jax.types import pytree_dataclass

FAR = 1.0e6  # placeholder distance (m) when no voxel is occupied

L_HIT = 0.85  # log(0.7 / 0.3)
L_MISS = -0.4  # log(0.4 / 0.6)
L_MIN = -2.0
L_MAX = 3.5


@pytree_dataclass
class VoxelGrid:
    """Log-odds occupancy f32[X,Y,Z] over the window with min corner ``origin`` f32[3];
    ``cell`` (m) is static."""

    log_odds: jax.Array
    origin: jax.Array
    cell: float = dataclasses.field(metadata=dict(static=True), default=0.5)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.log_odds.shape[-3:])


class Nearest(NamedTuple):
    point: jax.Array  # f32[3] nearest occupied point
    dist: jax.Array  # f32[] its distance


class SegmentNearest(NamedTuple):
    w3: jax.Array  # f32[3] occupied point nearest the segment
    w4: jax.Array  # f32[3] point of the segment nearest w3
    dist: jax.Array  # f32[] |w3 - w4|


def make_grid(shape, cell: float, origin) -> VoxelGrid:
    """An all-unknown map of ``shape`` (X, Y, Z) voxels of edge ``cell`` with min corner origin."""
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"grid shape must be three positive ints, got {shape}")
    if not cell > 0:
        raise ValueError(f"cell must be > 0, got {cell}")
    return VoxelGrid(jnp.zeros(shape, jnp.float32), jnp.asarray(origin, jnp.float32), float(cell))


def voxel_index(origin, cell, points):
    """Integer voxel indices int32[..., 3] of world points (may be outside the window)."""
    return jnp.floor((points - origin) / cell).astype(jnp.int32)


def voxel_centers(shape, origin, cell):
    """World centres f32[X,Y,Z,3] of all voxels."""
    idx = jnp.stack(jnp.meshgrid(*[jnp.arange(s) for s in shape], indexing="ij"), axis=-1)
    return origin + (idx.astype(jnp.float32) + 0.5) * cell


def _flat_drop_index(idx, ok, shape):
    """Flat index for scatter with ``mode='drop'``; entries not ``ok`` or outside -> dropped."""
    inside = ok & jnp.all((idx >= 0) & (idx < jnp.asarray(shape)), axis=-1)
    flat = (idx[..., 0] * shape[1] + idx[..., 1]) * shape[2] + idx[..., 2]
    return jnp.where(inside, flat, math.prod(shape))  # one past the end: dropped


def integrate_depth(
    grid: VoxelGrid,
    depth,
    camera: rd.Camera,
    position,
    rotation,
    *,
    step: float | None = None,
    free_margin: float | None = None,
    pixel_stride: int = 1,
    l_hit: float = L_HIT,
    l_miss: float = L_MISS,
    l_min: float = L_MIN,
    l_max: float = L_MAX,
) -> VoxelGrid:
    """Fuse one z-depth image (``render_depth`` conventions) taken from ``position`` with
    ``rotation`` (camera to world) into the map (see the module docstring for the rule).

    step          spacing of free-space samples along a ray (m); default ``cell / 2``
    free_margin   no free evidence within this distance of the endpoint (m); default ``cell``
    pixel_stride  use every ``pixel_stride``-th row and column only (cheaper)
    """
    cell = grid.cell
    shape = grid.shape
    step = 0.5 * cell if step is None else float(step)
    free_margin = cell if free_margin is None else float(free_margin)
    position = jnp.asarray(position, jnp.float32)
    rotation = jnp.asarray(rotation, jnp.float32)

    rays_cam = rd.camera_rays(camera)[::pixel_stride, ::pixel_stride].reshape(-1, 3)
    depth = jnp.asarray(depth, jnp.float32)[::pixel_stride, ::pixel_stride].reshape(-1)
    valid = jnp.isfinite(depth) & (depth >= camera.near) & (depth <= camera.far)
    t_hit = jnp.where(valid, depth, 0.0) / rays_cam[:, 0]  # distance along the unit ray
    dirs = rd._rotate(rays_cam, rotation)  # [P,3] world

    # Hits.
    ends = position + t_hit[:, None] * dirs
    hit_flat = _flat_drop_index(voxel_index(grid.origin, cell, ends), valid, shape)
    n_vox = math.prod(shape)
    hits = jnp.zeros((n_vox,), jnp.int32).at[hit_flat].add(1, mode="drop")

    # Free space: samples t_k = k * step, k = 0..n-1, kept where t_k < t_hit - free_margin.
    n = int(math.ceil(camera.max_ray_range / step))
    t = jnp.arange(n, dtype=jnp.float32) * step  # [n]
    pts = position + t[None, :, None] * dirs[:, None, :]  # [P,n,3]
    free_ok = valid[:, None] & (t[None, :] < (t_hit - free_margin)[:, None])
    free_flat = _flat_drop_index(voxel_index(grid.origin, cell, pts), free_ok, shape)
    misses = jnp.zeros((n_vox,), jnp.int32).at[free_flat.reshape(-1)].add(1, mode="drop")

    delta = jnp.where(hits > 0, l_hit, jnp.where(misses > 0, l_miss, 0.0)).reshape(shape)
    log_odds = jnp.clip(grid.log_odds + delta, l_min, l_max)
    return dataclasses.replace(grid, log_odds=log_odds)


def occupied(grid: VoxelGrid, threshold: float = 0.0) -> jax.Array:
    """bool[X,Y,Z]: voxels whose log-odds exceed ``threshold`` (unknown voxels are free)."""
    return grid.log_odds > threshold


def free(grid: VoxelGrid, threshold: float = 0.0) -> jax.Array:
    """bool[X,Y,Z]: voxels observed free (log-odds below ``-threshold``); unknown excluded."""
    return grid.log_odds < -threshold


def recenter(grid: VoxelGrid, new_origin) -> VoxelGrid:
    """Move the window by whole cells so that its origin is the lattice point nearest
    ``new_origin``; voxels that enter the window are unknown (0), those that leave are lost."""
    shift = jnp.round((jnp.asarray(new_origin, jnp.float32) - grid.origin) / grid.cell)
    shift = shift.astype(jnp.int32)
    shape = grid.shape
    idx = [jnp.arange(s) + shift[a] for a, s in enumerate(shape)]
    ok = [(i >= 0) & (i < s) for i, s in zip(idx, shape, strict=True)]
    clipped = [jnp.clip(i, 0, s - 1) for i, s in zip(idx, shape, strict=True)]
    moved = grid.log_odds[jnp.ix_(*clipped)]
    mask = ok[0][:, None, None] & ok[1][None, :, None] & ok[2][None, None, :]
    return VoxelGrid(
        jnp.where(mask, moved, 0.0), grid.origin + shift.astype(jnp.float32) * grid.cell, grid.cell
    )


# ---------------------------------------------------------------------------------------------
# Inflation


def ball_offsets(radius_cells: float) -> np.ndarray:
    """Integer offsets int[n,3] of the structuring element: i^2 + j^2 + k^2 <= r^2 + 1e-3."""
    r = int(math.floor(radius_cells + 1e-3))
    g = np.arange(-r, r + 1)
    o = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    return o[(o**2).sum(-1) <= radius_cells**2 + 1e-3]


def _shift_xy(a, i: int, j: int):
    """out[x, y] = a[x - i, y - j], False outside."""
    nx, ny = a.shape[0], a.shape[1]
    if abs(i) >= nx or abs(j) >= ny:
        return jnp.zeros_like(a)
    pad = ((max(i, 0), max(-i, 0)), (max(j, 0), max(-j, 0)), (0, 0))
    p = jnp.pad(a, pad)
    return p[max(-i, 0) : max(-i, 0) + nx, max(-j, 0) : max(-j, 0) + ny]


def inflate(occ, radius, cell: float | None = None, *, max_radius_cells: int | None = None):
    """Dilate bool[X,Y,Z] ``occ`` by the ball ``ball_offsets(radius / cell)`` (radius in metres
    when ``cell`` is given, else in cells). Cells outside the window count as free.

    ``radius`` may be traced (e.g. ``Params.delta``); then ``max_radius_cells`` (static) bounds
    it (larger radii are clamped to it). Implementation: z-runs from one cumulative sum, then
    one x-y shift per disc offset.
    """
    occ = jnp.asarray(occ, bool)
    r_cells = radius if cell is None else radius / cell
    if isinstance(r_cells, jax.core.Tracer):
        if max_radius_cells is None:
            raise ValueError("inflate: a traced radius needs a static max_radius_cells")
        r_max = int(max_radius_cells)
    else:
        r_cells = float(r_cells)
        if r_cells < 0:
            raise ValueError(f"inflate: radius must be >= 0, got {radius}")
        r_max = int(math.floor(r_cells + 1e-3))
        if max_radius_cells is not None:
            r_max = min(r_max, int(max_radius_cells))
    # Offsets (i, j) of the disc; a traced radius is clamped to max_radius_cells.
    disc2 = (r_max * r_max if isinstance(r_cells, jax.core.Tracer) else r_cells**2) + 1e-3
    r2 = jnp.minimum(jnp.asarray(r_cells, jnp.float32) ** 2 + 1e-3, disc2)

    def dilate(occ):
        nz = occ.shape[2]
        # zrun[k][x, y, z] = any(occ[x, y, z-k : z+k+1])
        cs = jnp.concatenate(
            [jnp.zeros(occ.shape[:2] + (1,), jnp.int32), jnp.cumsum(occ.astype(jnp.int32), 2)],
            axis=2,
        )
        z = np.arange(nz)
        zrun = jnp.stack(
            [
                cs[:, :, np.minimum(z + k + 1, nz)] - cs[:, :, np.maximum(z - k, 0)] > 0
                for k in range(r_max + 1)
            ]
        )
        out = jnp.zeros_like(occ)
        for i in range(-r_max, r_max + 1):
            for j in range(-r_max, r_max + 1):
                if i * i + j * j > disc2:
                    continue
                rem = r2 - (i * i + j * j)
                k = jnp.floor(jnp.sqrt(jnp.maximum(rem, 0.0))).astype(jnp.int32)
                k = jnp.minimum(k, r_max)
                col = jnp.where(rem >= 0, zrun[k], False)
                out = out | _shift_xy(col, i, j)
        return out

    if not isinstance(r_cells, jax.core.Tracer):
        return dilate(occ)
    # A traced radius below one cell leaves the centre offset only: the ball is the cell itself
    # (e.g. δ = 0.99 cell, the depth backend's default), so skip the disc loop.
    return jax.lax.cond(r2 < 1.0, lambda o: o, dilate, occ)


# ---------------------------------------------------------------------------------------------
# Nearest-obstacle queries


def any_true(x) -> jax.Array:
    """``jnp.any(x)`` of a large bool array, as an int8 maximum: XLA's CPU code splits a bool
    reduction over more than 32 elements into slow windowed reductions (~3x the time)."""
    return jnp.max(jnp.asarray(x, bool).reshape(-1).astype(jnp.int8)) > 0


def _axis_terms(q, origin, cell, shape, surface: bool):
    """Squared per-axis distances [s_a, n] from query points q [n,3] to each voxel slab (cube
    extent or centre) along axis a; the distance to a voxel is separable over the axes."""
    out = []
    for ax, s in enumerate(shape):
        lo = origin[ax] + jnp.arange(s, dtype=jnp.float32)[:, None] * cell  # [s,1]
        x = q[None, :, ax]  # [1,n]
        pt = jnp.clip(x, lo, lo + cell) if surface else lo + 0.5 * cell
        out.append((x - pt) ** 2)
    return out


def _first_argmin(x):
    """``jnp.argmin`` (first flat index of the minimum) of x f32[X, ...], by rows: the first
    row holding the minimum, then the first minimum in that row. Same index; several times
    faster on CPU than one (value, index) reduction over the whole grid."""
    rows = x.reshape(x.shape[0], -1)
    i = jnp.argmin(jnp.min(rows, axis=1))
    return i * rows.shape[1] + jnp.argmin(rows[i])


def _nearest_voxels(occ, origin, cell, q, surface: bool, max_columns: int | None, kernels="auto"):
    """Flat indices (v_first, v_any) of the occupied voxel nearest q[0] and of the one nearest
    any row of q f32[n,3] (ties: the lowest flat index; meaningless when nothing is occupied).

    Squared distances are broadcast sums of per-axis terms, over the whole window, or, when
    ``max_columns`` is given and at most that many (x, y) columns hold an occupied voxel, over
    those columns only (listed in flat order, so the same voxel wins the same ties, and each
    distance is the same float sum: the same answer for a fraction of the work; a forest
    window has ~200 of 1 600 such columns). On the CPU the native kernel runs the same sums
    over the occupied voxels only (``goflock_jax.native``; the same indices, tested).
    """
    gx, gy, gz = _axis_terms(q, origin, cell, occ.shape, surface)
    if native.use_native(kernels):  # the same sums over the occupied voxels only, in C++
        return native.nearest_voxels(occ, gx, gy, gz)
    nx, ny, nz = occ.shape

    def nearest(d2_of, occ_mask):  # d2_of(n) -> [..., n] for the first n samples
        # Two sums, not one shared [A, Z, n] array: each reduction then fuses with its sum.
        v_first = _first_argmin(jnp.where(occ_mask, d2_of(1)[..., 0], jnp.inf))
        if q.shape[0] == 1:
            return v_first, v_first
        d_any = jnp.where(occ_mask, jnp.min(d2_of(q.shape[0]), axis=-1), jnp.inf)
        return v_first, _first_argmin(d_any)

    def whole(_):
        def d2_of(n):
            return gx[:, None, None, :n] + gy[None, :, None, :n] + gz[None, None, :, :n]

        return nearest(d2_of, occ)

    if max_columns is None or max_columns >= nx * ny:
        return whole(None)
    count = jnp.cumsum(jnp.any(occ, axis=-1).reshape(-1).astype(jnp.int32))

    def listed(_):
        # j-th occupied column = first flat column whose running count reaches j + 1.
        rank = jnp.arange(max_columns)
        cols = jnp.minimum(jnp.searchsorted(count, rank + 1, method="scan"), nx * ny - 1)
        cx, cy = cols // ny, cols % ny

        def d2_of(n):
            return (gx[cx, :n] + gy[cy, :n])[:, None, :] + gz[None, :, :n]

        mask = occ.reshape(nx * ny, nz)[cols] & (rank < count[-1])[:, None]
        return tuple(cols[v // nz] * nz + v % nz for v in nearest(d2_of, mask))

    return jax.lax.cond(count[-1] <= max_columns, listed, whole, None)


def _voxel_lo(v, shape, origin, cell):
    idx = jnp.stack(jnp.unravel_index(v, shape)).astype(jnp.float32)
    return origin + idx * cell


def _nearest_point(occ, origin, cell, p, v, surface: bool) -> Nearest:
    lo = _voxel_lo(v, occ.shape, origin, cell)
    pt = jnp.clip(p, lo, lo + cell) if surface else lo + 0.5 * cell
    any_occ = any_true(occ)
    far_pt = p + jnp.array([FAR, 0.0, 0.0], jnp.float32)
    return Nearest(
        jnp.where(any_occ, pt, far_pt), jnp.where(any_occ, jnp.sqrt(jnp.sum((p - pt) ** 2)), FAR)
    )


def nearest_occupied(
    occ, origin, cell: float, p, surface: bool = True, max_columns: int | None = None,
    kernels: str = "auto",
) -> Nearest:  # fmt: skip
    """Occupied point nearest ``p`` f32[3] and its distance (see module docstring).
    ``max_columns``, ``kernels``: see :func:`nearest_and_segment`."""
    occ = jnp.asarray(occ, bool)
    origin = jnp.asarray(origin, jnp.float32)
    p = jnp.asarray(p, jnp.float32)
    v, _ = _nearest_voxels(occ, origin, cell, p[None], surface, max_columns, kernels)
    return _nearest_point(occ, origin, cell, p, v, surface)


def _project_on_segment(x, a, b):
    ab = b - a
    s = jnp.clip(jnp.dot(x - a, ab) / jnp.maximum(jnp.dot(ab, ab), 1e-12), 0.0, 1.0)
    return a + s * ab


def segment_nearest_occupied(
    occ, origin, cell: float, a, b, n_samples: int = 32, surface: bool = True,
    max_columns: int | None = None, kernels: str = "auto",
) -> SegmentNearest:  # fmt: skip
    """Occupied point w3 nearest the segment a→b, the point w4 of the segment nearest w3, and
    their distance.

    The segment is sampled at ``n_samples`` evenly spaced points (ends included); the voxel
    nearest any sample is chosen, then w4 is the exact projection of that voxel's point onto
    the segment and (``surface=True``) w3 is re-clamped to the chosen cube once more. ``dist``
    is therefore never above the sampled distance and exceeds the exact one by at most half the
    sample spacing. ``surface=False``: voxels are their centres (chosen on the samples, then
    projected exactly). ``max_columns``, ``kernels``: see :func:`nearest_and_segment`.
    """
    return nearest_and_segment(occ, origin, cell, a, b, n_samples, surface, max_columns, kernels)[1]


def nearest_and_segment(
    occ, origin, cell: float, a, b, n_samples: int = 32, surface: bool = True,
    max_columns: int | None = None, kernels: str = "auto",
) -> tuple[Nearest, SegmentNearest]:  # fmt: skip
    """``(nearest_occupied(occ, origin, cell, a), segment_nearest_occupied(..., a, b, ...))`` in
    one pass over the map (the segment's first sample is ``a``).

    ``max_columns`` (static int or None): search only the (x, y) columns holding an occupied
    voxel when there are at most that many (the same result, cheaper on sparse maps), else the
    whole window. ``kernels``: "native" (the C++ nearest-voxel search), "xla" or "auto"
    (``native.resolve``); the same answer either way.
    """
    occ = jnp.asarray(occ, bool)
    origin = jnp.asarray(origin, jnp.float32)
    a = jnp.asarray(a, jnp.float32)
    b = jnp.asarray(b, jnp.float32)
    s = jnp.linspace(0.0, 1.0, n_samples, dtype=jnp.float32) if n_samples > 1 else jnp.zeros(1)
    q = a + s[:, None] * (b - a)  # [n,3]
    v_a, v = _nearest_voxels(occ, origin, cell, q, surface, max_columns, kernels)
    any_occ = any_true(occ)
    lo_v = _voxel_lo(v, occ.shape, origin, cell)
    hi_v = lo_v + cell
    near_v = jnp.clip(q, lo_v, hi_v) if surface else jnp.broadcast_to(lo_v + 0.5 * cell, q.shape)
    k = jnp.argmin(jnp.sum((q - near_v) ** 2, axis=-1))
    if surface:
        w3 = jnp.clip(q[k], lo_v, hi_v)
        w4 = _project_on_segment(w3, a, b)
        w3 = jnp.clip(w4, lo_v, hi_v)
    else:
        w3 = 0.5 * (lo_v + hi_v)
    w4 = _project_on_segment(w3, a, b)
    dist = jnp.sqrt(jnp.sum((w3 - w4) ** 2))
    far = jnp.array([FAR, 0.0, 0.0], jnp.float32)
    segment = SegmentNearest(
        jnp.where(any_occ, w3, a + far),
        jnp.where(any_occ, w4, a),
        jnp.where(any_occ, dist, FAR),
    )
    return _nearest_point(occ, origin, cell, a, v_a, surface), segment
