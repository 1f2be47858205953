"""Exact geometry of a ``World``: signed distances, nearest points, segment queries,
rasterisation and the candidate index (JAX), plus float64 NumPy references for host checks.

Geometry (``signed_distance``, ``nearest_obstacle_point``, ``segment_obstacle_closest``,
``rasterize``) is written for one world and one point/segment; jit, vmap and grad it freely.
Values and gradients are finite everywhere, including box centres, cylinder axes and ellipsoid
centres. The signed distance of the world is the minimum over valid primitives; it is exact
outside the union and, inside, it is the (negative) depth into the deepest containing primitive
(the usual union-of-SDFs approximation where primitives overlap). With no valid primitive it is
``FAR`` (1e6) and the nearest point is the far placeholder ``p + (FAR, 0, 0)``. Padding
primitives (``mask == False``, see `world`) are replaced by ``FAR`` before any reduction.

Ellipsoid distance is exact up to float32 round-off: the nearest point solves Eberly's 1-D root
``sum_i (e_i y_i / (u + e_i^2 - e_min^2))^2 = 1`` on ``u > 0`` (``u = t + e_min^2`` in Eberly's
notation, which keeps relative precision near the centre) by safeguarded Newton iterations on
``1/sqrt(S(u)) - 1`` (linear for a sphere), inside the bracket ``[lo, hi]`` derived below; the
degenerate case (point inside on the plane of the smallest axis, no root) is handled in closed
form. The root is ``stop_gradient``-ed and the distance is ``|p - x*|``, whose gradient is the
exact one by the envelope theorem (gradients w.r.t. ellipsoid radii are therefore not provided).
"""

from __future__ import annotations

import math
import os
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax import native
from goflock_jax.numerics import TINY, safe_norm
from goflock_jax.types import World, pytree_dataclass

FAR = 1e6  # distance reported when no valid primitive exists; far-away placeholder offset
_TINY = 1e-30
_ELL_ITERS = 12  # safeguarded Newton iterations for the ellipsoid root
_ELL_UNROLL = 4  # fori_loop unroll of those iterations

# --------------------------------------------------------------------------------------------
# NumPy (float64) signed distances: validation and host-side checks
# --------------------------------------------------------------------------------------------


def _np_box_sd(p, c, size, yaw):
    d = p[:, None, :] - c[None]
    cs, sn = np.cos(yaw)[None], np.sin(yaw)[None]
    q = np.stack([cs * d[..., 0] + sn * d[..., 1], -sn * d[..., 0] + cs * d[..., 1], d[..., 2]], -1)
    e = np.abs(q) - 0.5 * size[None]
    return np.linalg.norm(np.maximum(e, 0), axis=-1) + np.minimum(e.max(-1), 0)


def _np_cyl_sd(p, c, r, z):
    rho = np.linalg.norm(p[:, None, :2] - c[None], axis=-1)
    er = rho - r[None]
    ez = np.abs(p[:, None, 2] - 0.5 * (z[None, :, 0] + z[None, :, 1])) - 0.5 * (
        z[None, :, 1] - z[None, :, 0]
    )
    e = np.stack([er, ez], -1)
    return np.linalg.norm(np.maximum(e, 0), axis=-1) + np.minimum(e.max(-1), 0)


def _np_ell_sd(p, c, radii, iters: int = 200):
    """Eberly's root by bisection in float64 (host-side, few points)."""
    if c.shape[0] == 0:  # no ellipsoid: skip the 200 bisection steps on empty arrays
        return np.zeros((p.shape[0], 0))
    y = np.abs(p[:, None, :] - c[None])
    e = np.broadcast_to(radii[None], y.shape)
    emin = e.min(-1, keepdims=True)
    dd = (e - emin) * (e + emin)
    ey = e * y

    def s_of(u):
        den = np.maximum(u[..., None] + dd, _TINY)
        with np.errstate(over="ignore"):
            return np.sum((ey / den) ** 2, -1)

    lo = np.zeros(y.shape[:-1])
    hi = np.maximum(np.linalg.norm(ey, axis=-1), 1e-300)
    degenerate = s_of(lo) <= 1.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        right = s_of(mid) < 1.0
        hi = np.where(right, mid, hi)
        lo = np.where(right, lo, mid)
    u = np.where(degenerate, 0.0, 0.5 * (lo + hi))
    x = e * e * y / np.maximum(u[..., None] + dd, _TINY)
    k = np.argmin(e, -1)
    rest = np.sum((x / e) ** 2, -1) - np.take_along_axis((x / e) ** 2, k[..., None], -1)[..., 0]
    fill = emin[..., 0] * np.sqrt(np.maximum(0.0, 1.0 - rest))
    onehot = np.arange(3) == k[..., None]
    x = np.where(degenerate[..., None] & onehot, fill[..., None], x)
    x = x / np.sqrt(np.maximum(np.sum((x / e) ** 2, -1, keepdims=True), _TINY))
    dist = np.linalg.norm(y - x, axis=-1)
    inside = np.sum((y / e) ** 2, -1) < 1.0
    return np.where(inside, -dist, dist)


def np_primitive_distances(world: World, points) -> dict[str, np.ndarray]:
    """Signed distance (float64) of each point to each valid primitive, per kind: [N, K_kind]."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    w = {k: np.asarray(v) for k, v in vars(world).items()}
    bm, cm, em = w["box_mask"].astype(bool), w["cyl_mask"].astype(bool), w["ell_mask"].astype(bool)
    f64 = lambda k, m: w[k][m].astype(np.float64)  # noqa: E731
    return {
        "box": _np_box_sd(p, f64("box_center", bm), f64("box_size", bm), f64("box_yaw", bm)),
        "cylinder": _np_cyl_sd(p, f64("cyl_center", cm), f64("cyl_radius", cm), f64("cyl_z", cm)),
        "ellipsoid": _np_ell_sd(p, f64("ell_center", em), f64("ell_radii", em)),
    }


def np_signed_distance(world: World, points) -> np.ndarray:
    """Host-side (NumPy float64) signed distance of each point [N, 3] to an unbatched world."""
    per = np_primitive_distances(world, points)
    n = np.asarray(points).reshape(-1, 3).shape[0]
    cols = [v for v in per.values() if v.shape[1]]
    return np.min(np.concatenate(cols, 1), 1) if cols else np.full(n, FAR)


# --------------------------------------------------------------------------------------------
# JAX geometry
# --------------------------------------------------------------------------------------------


def _sign(x):
    return jnp.where(x >= 0, 1.0, -1.0)


# Boxes and cylinders by the component-wise formulas (`_box`, `_cylinder`: several times faster
# under vmap); False: the same formulas over [3] / [2] vectors (`_box_stacked`, ...), the
# reference the tests compare to. The two differ only in float32 rounding: XLA fuses
# a*a + b*b of the component-wise norm into one multiply-add, the vector form rounds each
# square (within 2 ulps of each other, and both within float32 round-off of the float64 NumPy
# reference; tested). GOFLOCK_REFERENCE_GEOMETRY=1 in the environment selects the vector
# formulas from the start: results taken before the component-wise ones (the committed sweeps of
# docs/results.md, docs/tuning.md) are then reproduced bit for bit. Set before the first
# compile: a compiled program keeps the formulas it was traced with.
FLAT_PRIMITIVES = os.environ.get("GOFLOCK_REFERENCE_GEOMETRY", "0") != "1"


def _norm_of(*xs):
    """`safe_norm` of the vector of scalars ``xs``, written component-wise (see `_box`)."""
    sq = xs[0] * xs[0]
    for x in xs[1:]:
        sq = sq + x * x
    nonzero = sq > TINY
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def _box(p, c, size, yaw):
    """(signed distance, nearest surface point) of one yawed box.

    Written component-wise (scalars, no [3] reductions), like `_ellipsoid_nearest_local`: under
    vmap over primitives and points every operation is a flat elementwise op, which XLA
    vectorises; the arithmetic is that of ``safe_norm`` over the stacked components."""
    cs, sn = jnp.cos(yaw), jnp.sin(yaw)
    d0, d1, d2 = p[0] - c[0], p[1] - c[1], p[2] - c[2]
    q = (cs * d0 + sn * d1, -sn * d0 + cs * d1, d2)
    h = (0.5 * size[0], 0.5 * size[1], 0.5 * size[2])
    e = tuple(jnp.abs(qi) - hi for qi, hi in zip(q, h, strict=True))
    emax = jnp.maximum(jnp.maximum(e[0], e[1]), e[2])
    sd = _norm_of(*(jnp.maximum(ei, 0.0) for ei in e)) + jnp.minimum(emax, 0.0)
    # the face of the largest e (the first on ties, as argmax)
    first = (e[0] >= e[1]) & (e[0] >= e[2])
    is_face = (first, ~first & (e[1] >= e[2]), ~first & ~(e[1] >= e[2]))
    loc = tuple(
        jnp.where(emax > 0, jnp.clip(qi, -hi, hi), jnp.where(fi, _sign(qi) * hi, qi))
        for qi, hi, fi in zip(q, h, is_face, strict=True)
    )
    pt = jnp.stack([cs * loc[0] - sn * loc[1], sn * loc[0] + cs * loc[1], loc[2]]) + c
    return sd, pt


def _cylinder(p, c, r, z):
    """(signed distance, nearest surface point) of one vertical finite cylinder (component-wise,
    as `_box`)."""
    dx, dy = p[0] - c[0], p[1] - c[1]
    rho = _norm_of(dx, dy)
    zc, hz = 0.5 * (z[0] + z[1]), 0.5 * (z[1] - z[0])
    dz = p[2] - zc
    er, ez = rho - r, jnp.abs(dz) - hz
    emax = jnp.maximum(er, ez)
    sd = _norm_of(jnp.maximum(er, 0.0), jnp.maximum(ez, 0.0)) + jnp.minimum(emax, 0.0)
    safe_rho = jnp.where(rho > 0, rho, 1.0)
    ux = jnp.where(rho > 0, dx / safe_rho, 1.0)
    uy = jnp.where(rho > 0, dy / safe_rho, 0.0)
    rim_x, rim_y = c[0] + ux * r, c[1] + uy * r
    outside = emax > 0
    side = er >= ez  # inside: the side wall is nearer than the caps
    use_rim = jnp.where(outside, rho > r, side)
    zz = jnp.where(outside, jnp.clip(p[2], z[0], z[1]), jnp.where(side, p[2], zc + _sign(dz) * hz))
    return sd, jnp.stack([jnp.where(use_rim, rim_x, p[0]), jnp.where(use_rim, rim_y, p[1]), zz])


def _box_stacked(p, c, size, yaw):
    """`_box` over [3] vectors (the reference formulas, ``FLAT_PRIMITIVES = False``)."""
    cs, sn = jnp.cos(yaw), jnp.sin(yaw)
    d = p - c
    q = jnp.stack([cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1], d[2]])
    h = 0.5 * size
    e = jnp.abs(q) - h
    emax = jnp.max(e)
    sd = safe_norm(jnp.maximum(e, 0.0)) + jnp.minimum(emax, 0.0)
    face = jnp.where(jnp.arange(3) == jnp.argmax(e), _sign(q) * h, q)
    loc = jnp.where(emax > 0, jnp.clip(q, -h, h), face)
    pt = jnp.stack([cs * loc[0] - sn * loc[1], sn * loc[0] + cs * loc[1], loc[2]]) + c
    return sd, pt


def _cylinder_stacked(p, c, r, z):
    """`_cylinder` over [2] vectors (the reference formulas)."""
    dxy = p[:2] - c
    rho = safe_norm(dxy)
    zc, hz = 0.5 * (z[0] + z[1]), 0.5 * (z[1] - z[0])
    dz = p[2] - zc
    er, ez = rho - r, jnp.abs(dz) - hz
    emax = jnp.maximum(er, ez)
    sd = safe_norm(jnp.stack([jnp.maximum(er, 0.0), jnp.maximum(ez, 0.0)])) + jnp.minimum(emax, 0.0)
    unit = jnp.where(rho > 0, dxy / jnp.where(rho > 0, rho, 1.0), jnp.array([1.0, 0.0]))
    rim = c + unit * r
    outside = emax > 0
    side = er >= ez  # inside: the side wall is nearer than the caps
    xy = jnp.where(outside, jnp.where(rho > r, rim, p[:2]), jnp.where(side, rim, p[:2]))
    zz = jnp.where(outside, jnp.clip(p[2], z[0], z[1]), jnp.where(side, p[2], zc + _sign(dz) * hz))
    return sd, jnp.concatenate([xy, zz[None]])


def _ellipsoid_nearest_local(y, e):
    """Nearest point of the ellipsoid sum (x/e)^2 = 1 to y >= 0 (first octant), float32.

    S(u) = sum (e_i y_i / (u + d_i))^2, d_i = e_i^2 - e_min^2 >= 0, is decreasing on u > 0 and
    the nearest point is x_i = e_i^2 y_i / (u* + d_i) at S(u*) = 1. Bracket: S(u) >= (e_i y_i /
    (u + d_i))^2 gives u* >= e_i y_i - d_i; S(u) >= |e y|^2 / (u + d_max)^2 gives
    u* >= |e y| - d_max; S(u) <= |e y|^2 / u^2 gives u* <= |e y|. Newton runs on
    H(u) - 1 = S^-1/2 - 1 (increasing, exactly linear for a sphere) from the lower bound, with
    bisection whenever a step leaves the bracket. If S(0) <= 1 (only when every smallest-axis
    coordinate is 0) there is no root: u* = 0 and the smallest-axis coordinate comes from the
    surface equation (Eberly's degenerate case).
    """
    # Written component-wise (tuples of three scalars): under vmap every operation is a flat
    # elementwise op over the batch, which XLA vectorises far better than [..., 3] reductions.
    ys, es = (y[0], y[1], y[2]), (e[0], e[1], e[2])
    emin = jnp.minimum(jnp.minimum(es[0], es[1]), es[2])
    dd = tuple((ei - emin) * (ei + emin) for ei in es)
    ey = tuple(ei * yi for ei, yi in zip(es, ys, strict=True))

    def s_and_ds(u):
        inv = tuple(1.0 / jnp.maximum(u + di, _TINY) for di in dd)
        r = tuple(eyi * ii for eyi, ii in zip(ey, inv, strict=True))
        r2 = tuple(ri * ri for ri in r)
        return r2[0] + r2[1] + r2[2], r2[0] * inv[0] + r2[1] * inv[1] + r2[2] * inv[2]

    ey_sq = ey[0] ** 2 + ey[1] ** 2 + ey[2] ** 2
    ey_norm = jnp.where(ey_sq > 0, jnp.sqrt(jnp.where(ey_sq > 0, ey_sq, 1.0)), 0.0)
    dmax = jnp.maximum(jnp.maximum(dd[0], dd[1]), dd[2])
    lo = jnp.maximum(ey_norm - dmax, 0.0)
    for eyi, di in zip(ey, dd, strict=True):
        lo = jnp.maximum(lo, eyi - di)
    hi = jnp.maximum(ey_norm, lo)
    # S(0) without dividing by a tiny constant (XLA may fold and reassociate such constants
    # into inf * 0 when the radii are compile-time constants): a smallest-axis term is 0 or inf.
    s0 = jnp.zeros_like(emin)
    for eyi, di in zip(ey, dd, strict=True):
        ri = eyi / jnp.where(di > 0, di, 1.0)
        s0 = s0 + jnp.where(di > 0, ri * ri, jnp.where(eyi > 0, jnp.inf, 0.0))
    degenerate = s0 <= 1.0

    def newton(_, carry):
        u, lo, hi = carry
        s, ds = s_and_ds(u)
        h = jax.lax.rsqrt(jnp.maximum(s, _TINY))
        g = h - 1.0
        lo = jnp.where(g < 0, u, lo)
        hi = jnp.where(g >= 0, u, hi)
        un = u - g / (h * h * h * ds)
        ok = jnp.isfinite(un) & (un > lo) & (un < hi)
        return jnp.where(ok, un, 0.5 * (lo + hi)), lo, hi

    u, _, _ = jax.lax.fori_loop(0, _ELL_ITERS, newton, (lo, lo, hi), unroll=_ELL_UNROLL)
    u = jnp.where(degenerate, 0.0, u)
    x = [ei * ei * yi / jnp.maximum(u + di, _TINY) for ei, yi, di in zip(es, ys, dd, strict=True)]
    # Degenerate case: the (first) smallest axis takes the rest of the surface equation.
    k = jnp.where(es[0] == emin, 0, jnp.where(es[1] == emin, 1, 2))
    q2 = [(xi / ei) ** 2 for xi, ei in zip(x, es, strict=True)]
    total = q2[0] + q2[1] + q2[2]
    for i in range(3):
        fill = emin * jnp.sqrt(jnp.maximum(1.0 - (total - q2[i]), 0.0))
        x[i] = jnp.where(degenerate & (k == i), fill, x[i])
    scale = jax.lax.rsqrt(
        jnp.maximum(sum((xi / ei) ** 2 for xi, ei in zip(x, es, strict=True)), _TINY)
    )
    return jnp.stack([xi * scale for xi in x])


def _ellipsoid(p, c, radii):
    """(signed distance, nearest surface point) of one axis-aligned ellipsoid."""
    d = p - c
    x = jax.lax.stop_gradient(_ellipsoid_nearest_local(jnp.abs(d), radii) * _sign(d))
    dist = safe_norm(d - x)
    inside = jnp.sum((d / radii) ** 2) < 1.0
    return jnp.where(inside, -dist, dist), c + x


def _primitives(world: World, p):
    """Signed distances [K] (FAR where masked) and nearest points [K, 3] over all primitives."""
    p = jnp.asarray(p, jnp.float32)
    box, cylinder = (_box, _cylinder) if FLAT_PRIMITIVES else (_box_stacked, _cylinder_stacked)
    sb, pb = jax.vmap(box, (None, 0, 0, 0))(p, world.box_center, world.box_size, world.box_yaw)
    sc, pc = jax.vmap(cylinder, (None, 0, 0, 0))(p, world.cyl_center, world.cyl_radius, world.cyl_z)
    se, pe = jax.vmap(_ellipsoid, (None, 0, 0))(p, world.ell_center, world.ell_radii)
    sd = jnp.concatenate([
        jnp.where(world.box_mask, sb, FAR),
        jnp.where(world.cyl_mask, sc, FAR),
        jnp.where(world.ell_mask, se, FAR),
    ])  # fmt: skip
    return sd, jnp.concatenate([pb, pc, pe])


def primitive_distances(world: World, p) -> tuple[jax.Array, jax.Array]:
    """Per primitive (boxes, cylinders, ellipsoids, in that order): signed distance f32[K] from
    ``p`` f32[3] (FAR where masked) and nearest surface point f32[K,3] (see
    nearest_obstacle_point)."""
    return _primitives(world, p)


def signed_distance(world: World, p) -> jax.Array:
    """Signed distance f32[] from ``p`` f32[3] to the obstacles (negative inside; FAR if none)."""
    sd, _ = _primitives(world, p)
    return jnp.min(sd)


def nearest_obstacle_point(world: World, p) -> tuple[jax.Array, jax.Array]:
    """(point f32[3], signed distance f32[]): the obstacle surface point nearest ``p``.

    Outside all obstacles this is the exact nearest surface point (the paper's virtual agent w2)
    and the distance is |p - point|; inside, it is the nearest surface point of the primitive
    ``p`` is deepest in and the distance is minus that depth. With no valid primitive it is
    ``p + (FAR, 0, 0)`` and ``FAR``.
    """
    p = jnp.asarray(p, jnp.float32)
    sd, pts = _primitives(world, p)
    k = jnp.argmin(sd)
    dist = sd[k]
    far = p + jnp.array([FAR, 0.0, 0.0], jnp.float32)
    return jnp.where(dist >= FAR, far, pts[k]), dist


# --------------------------------------------------------------------------------------------
# Candidate index: the same exact queries against a few primitives per cell
# --------------------------------------------------------------------------------------------

INDEX_CELL = 1.0  # edge of a candidate-index cell (m)
# Candidate slots per cell for boxes, cylinders, ellipsoids (at most the kind's capacity): the
# most a 1 m cell of the scenario worlds needs (pillars: 4 boxes or 4 cylinders; forest: 8
# canopy ellipsoids); a cell needing more is inexact (exhaustive fallback).
INDEX_SLOTS = (4, 4, 8)
_INDEX_MARGIN = 0.01  # m: bounds widened by far more than float32 round-off of the distances


@pytree_dataclass
class GeometryIndex:
    """Candidate primitives of one world per cell of a regular grid (`geometry_index`).

    origin         f32[3]          min corner of the grid; cell (i, j, k) spans
                                   [origin + (i, j, k) * cell, + cell), cell = ``INDEX_CELL``
    box, cyl, ell  int32[G.., S]   candidate indices of each kind, ascending (S slots of the
                                   kind, ``INDEX_SLOTS``)
    box_ok, ...    bool[G.., S]    the slot holds a candidate
    exact          bool[Gx,Gy,Gz]  every primitive that can be nearest a point of the cell is a
                                   candidate (False where a kind has more than its S)
    """

    origin: jax.Array
    box: jax.Array
    box_ok: jax.Array
    cyl: jax.Array
    cyl_ok: jax.Array
    ell: jax.Array
    ell_ok: jax.Array
    exact: jax.Array


def _primitive_boxes(world: World):
    """Per primitive (boxes, cylinders, ellipsoids concatenated): an axis-aligned box around it
    (centre, half-size) and one inside it (centre, half-size), and the valid mask."""
    cs, sn = jnp.abs(jnp.cos(world.box_yaw)), jnp.abs(jnp.sin(world.box_yaw))
    h = 0.5 * world.box_size
    box_out = jnp.stack([cs * h[:, 0] + sn * h[:, 1], sn * h[:, 0] + cs * h[:, 1], h[:, 2]], -1)
    # A yawed rectangle holds the disc of its smaller half-side, which holds the axis-aligned
    # square of half-side r / sqrt 2 (0.7 < 1 / sqrt 2); an ellipsoid holds the box of its
    # semi-axes / sqrt 3 (0.57 < 1 / sqrt 3).
    box_in_xy = 0.7 * jnp.minimum(h[:, 0], h[:, 1])
    box_in = jnp.stack([box_in_xy, box_in_xy, h[:, 2]], -1)
    r = world.cyl_radius
    z0, z1 = world.cyl_z[:, 0], world.cyl_z[:, 1]
    zc, hz = 0.5 * (z0 + z1), 0.5 * (z1 - z0)
    cyl_c = jnp.concatenate([world.cyl_center, zc[:, None]], -1)
    cyl_out = jnp.stack([r, r, hz], -1)
    cyl_in = jnp.stack([0.7 * r, 0.7 * r, hz], -1)
    centre = jnp.concatenate([world.box_center, cyl_c, world.ell_center])
    outer = jnp.concatenate([box_out, cyl_out, world.ell_radii])
    inner = jnp.concatenate([box_in, cyl_in, 0.57 * world.ell_radii])
    valid = jnp.concatenate([world.box_mask, world.cyl_mask, world.ell_mask])
    return centre, outer, inner, valid


def _cell_candidates(centre, outer, inner, valid, c, half):
    """bool[K]: primitives that may be nearest some point of the cell (centre c, half-edge half).

    For a point q of the cell, primitive j's signed distance is at least the distance from the
    cell to j's outer box (LB_j; q is outside j when that is > 0) and at most q's distance to
    j's inner box (<= UB_j, its largest over the cell). A primitive with LB_j > min_i UB_i is
    farther from every point of the cell than the primitive that attains min_i UB_i: it is
    never the nearest and never ties with it.
    """
    lb = safe_norm(jnp.maximum(jnp.abs(c - centre) - outer - half, 0.0)) - _INDEX_MARGIN
    ub = safe_norm(jnp.maximum(jnp.abs(c - centre) + half - inner, 0.0)) + _INDEX_MARGIN
    min_ub = jnp.min(jnp.where(valid, ub, jnp.inf))
    return valid & (lb <= min_ub)


def index_pays(capacity: tuple[int, int, int]) -> bool:
    """Whether rasterising through the index is faster than over every primitive, by a cost
    model measured on the scenario worlds (one ellipsoid ~ 10 boxes or cylinders): exhaustive
    was faster for the pillar fields fitted to a batch (24 + 24 + 1 slots: 33 vs 42 ms per
    scenario), the index for the forest (1 + 48 + 72: 0.72 vs 2.0 s)."""
    nb, nc, ne = capacity
    return nb + nc + 10 * ne > 100


def index_shape(bounds_shape: tuple[int, int, int], grid_cell: float) -> tuple[int, int, int]:
    """Index grid covering a planner grid of ``bounds_shape`` cells of ``grid_cell`` m."""
    return tuple(int(math.ceil(n * grid_cell / INDEX_CELL - 1e-6)) for n in bounds_shape)


def geometry_index(world: World, origin, shape: tuple[int, int, int]) -> GeometryIndex:
    """Candidate index of ``world`` over ``shape`` (static) cells of ``INDEX_CELL`` m from
    ``origin`` f32[3]. Queries outside it, or in a cell that is not ``exact``, fall back to all
    primitives, so the indexed queries equal the exhaustive ones everywhere."""
    origin = jnp.asarray(origin, jnp.float32)
    nb, nc, ne = world.capacity
    slots = [min(k, n) for k, n in zip(INDEX_SLOTS, (nb, nc, ne), strict=True)]
    centre, outer, inner, valid = _primitive_boxes(world)
    half = jnp.float32(0.5 * INDEX_CELL)
    nx, ny, nz = (int(n) for n in shape)
    jj, kk = jnp.meshgrid(jnp.arange(ny), jnp.arange(nz), indexing="ij")
    yz = jnp.stack([jj.ravel(), kk.ravel()], -1).astype(jnp.float32)

    def cell(c):
        cand = _cell_candidates(centre, outer, inner, valid, c, half)
        out, exact = [], jnp.array(True)
        for flags, n_slots in zip(jnp.split(cand, [nb, nb + nc]), slots, strict=True):
            if n_slots == 0:  # a kind without slots (`world.fit_capacity(drop_unused=True)`)
                out += [jnp.zeros((0,), jnp.int32), jnp.zeros((0,), bool)]
                continue
            # the first n_slots flagged indices, ascending: one first-True search per slot
            idx, ok, left = [], [], flags
            for _ in range(n_slots):
                k = jnp.argmax(left)
                idx.append(k)
                ok.append(left[k])
                left = left & (jnp.arange(flags.shape[0]) != k)
            out += [jnp.stack(idx).astype(jnp.int32), jnp.stack(ok)]
            exact = exact & ~jnp.any(left)
        return (*out, exact)

    def slab(i):
        idx = jnp.concatenate([jnp.full((ny * nz, 1), i, jnp.float32), yz], -1)
        res = jax.vmap(cell)(origin + (idx + 0.5) * INDEX_CELL)
        return jax.tree_util.tree_map(lambda x: x.reshape(ny, nz, *x.shape[1:]), res)

    fields = jax.lax.map(slab, jnp.arange(nx, dtype=jnp.float32))
    return GeometryIndex(origin, *fields)


def _kind_primitives(world: World, index_slots, p):
    """`_primitives` of the sub-world made of the primitives in ``index_slots`` = (box, box_ok,
    cyl, cyl_ok, ell, ell_ok) slot arrays (empty slots masked): signed distances [S] and
    nearest points [S, 3], in the order of `_primitives` (ascending within a kind)."""
    box, box_ok, cyl, cyl_ok, ell, ell_ok = index_slots
    sub = World(
        box_center=world.box_center[box], box_size=world.box_size[box],
        box_yaw=world.box_yaw[box], box_mask=box_ok & world.box_mask[box],
        cyl_center=world.cyl_center[cyl], cyl_radius=world.cyl_radius[cyl],
        cyl_z=world.cyl_z[cyl], cyl_mask=cyl_ok & world.cyl_mask[cyl],
        ell_center=world.ell_center[ell], ell_radii=world.ell_radii[ell],
        ell_mask=ell_ok & world.ell_mask[ell],
        bounds=world.bounds, starts=world.starts, goal=world.goal,
    )  # fmt: skip
    return _primitives(sub, p)


def _slots_of_nearest(world: World, p, like):
    """Slot arrays shaped as ``like`` holding only the primitive nearest ``p`` (first on ties)
    among all of them: the exhaustive answer, as candidates."""
    sd, _ = _primitives(world, p)
    k = jnp.argmin(sd)
    nb, nc, ne = world.capacity
    out = []
    for lo, n, idx, ok in zip((0, nb, nb + nc), (nb, nc, ne), like[::2], like[1::2], strict=True):
        mine = (k >= lo) & (k < lo + n)
        out += [
            jnp.zeros_like(idx).at[0].set(jnp.where(mine, k - lo, 0).astype(idx.dtype)),
            jnp.zeros_like(ok).at[0].set(mine),
        ]
    return tuple(out)


def _indexed_slots(world: World, index: GeometryIndex, p):
    """The candidate slots of the cell holding ``p``; where that cell is outside the index or
    not exact, the exhaustive nearest primitive instead (a while loop of 0 or 1 rounds: under
    vmap it runs only when some row needs it). Integer slots only: no gradient flows here."""
    p = jax.lax.stop_gradient(p)
    shape = index.exact.shape
    ci = jnp.floor((p - index.origin) / INDEX_CELL).astype(jnp.int32)
    inside = jnp.all((ci >= 0) & (ci < jnp.asarray(shape)))
    ci = jnp.clip(ci, 0, jnp.asarray(shape) - 1)
    at = (ci[0], ci[1], ci[2])
    slots = tuple(
        getattr(index, f)[at] for f in ("box", "box_ok", "cyl", "cyl_ok", "ell", "ell_ok")
    )
    exact = inside & index.exact[at]

    def exhaustive(state):
        _, slots, rounds = state
        # p * 1.0, written so that XLA cannot see that it does not change from round to round:
        # a loop-invariant body would be hoisted out of the loop and run every time.
        q = p * (1.0 + 0.0 * rounds.astype(p.dtype))
        return jnp.array(True), _slots_of_nearest(world, q, slots), rounds + 1

    state = (exact, slots, jnp.int32(0))
    return jax.lax.while_loop(lambda state: ~state[0], exhaustive, state)[1]


def signed_distance_indexed(world: World, index: GeometryIndex, p) -> jax.Array:
    """`signed_distance` through the candidate index: the minimum over the primitives that can
    be nearest, each by the same float32 formula, so the same value up to XLA's rounding: it may
    contract a multiply-add of the formula differently in another compiled program (within 2
    float32 ulps, tested)."""
    p = jnp.asarray(p, jnp.float32)
    sd, _ = _kind_primitives(world, _indexed_slots(world, index, p), p)
    return jnp.min(sd)


def _project_to_segment(q, a, ab, len2):
    t = jnp.dot(q - a, ab) / jnp.where(len2 > 0, len2, 1.0)
    return a + jnp.clip(t, 0.0, 1.0) * ab


def segment_obstacle_closest(
    world: World, a, b, n_samples: int = 32, n_refine: int = 4, kernels: str = "xla"
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(w3, w4, distance) for the segment a→b (the paper's virtual agents).

    w3 is the obstacle point nearest the segment, w4 the segment point nearest w3 (the
    projection of w3, clamped to the segment), distance = signed_distance(world, w4) (<= 0 when
    the segment enters an obstacle; then w3 is the surface point of the primitive entered deepest).
    Method: ``n_samples`` uniform samples (static), the one of least signed distance is refined by
    ``n_refine`` alternating projections (nearest obstacle point, back onto the segment), which
    never increase the distance outside obstacles. Degenerate a == b gives w4 = a. Where
    ``kernels`` resolves to native and `_native_geometry` holds, the samples' distances come
    from `native.nearest_sample` (the same bits).
    """
    a = jnp.asarray(a, jnp.float32)
    b = jnp.asarray(b, jnp.float32)
    ab = b - a
    len2 = jnp.dot(ab, ab)
    ts = jnp.linspace(0.0, 1.0, max(int(n_samples), 2), dtype=jnp.float32)
    samples = a + ts[:, None] * ab
    if _native_geometry(world, kernels):
        nearest, least = native.nearest_sample(samples, *_native_primitives(world), FAR)
    else:
        sds = jax.vmap(lambda s: signed_distance(world, s))(samples)
        nearest, least = jnp.argmin(sds), jnp.min(sds)
    s0 = samples[nearest]

    def refine(_, s):
        w3, _ = nearest_obstacle_point(world, s)
        return _project_to_segment(w3, a, ab, len2)

    s = jax.lax.fori_loop(0, n_refine, refine, s0)
    s = jnp.where(signed_distance(world, s) <= least, s, s0)
    w3, _ = nearest_obstacle_point(world, s)
    w4 = _project_to_segment(w3, a, ab, len2)
    return w3, w4, signed_distance(world, w4)


def known_grid_origin(world: World) -> jax.Array:
    """Origin (minimum corner) of the known-map grid: the world's bounds minimum."""
    return world.bounds[..., 0, :]


def rasterize(
    world: World,
    origin,
    cell,
    shape: tuple[int, int, int],
    inflate,
    index: GeometryIndex = None,
    kernels: str = "xla",
) -> jax.Array:
    """bool[X, Y, Z]: cell (i, j, k) is occupied when the signed distance at its centre
    ``origin + (idx + 0.5) * cell`` is < ``inflate``. ``shape`` is static; one x-slab at a time.
    With a `geometry_index` of the world built from the same ``origin`` the distances run
    through it: the same occupancy (tested; only a centre within float32 rounding of
    ``inflate`` could differ), a few candidates per cell instead of every primitive (faster
    where `index_pays`). Without an index, in a world without ellipsoid slots, the native
    kernel runs where ``kernels`` resolves to it, the component-wise formulas are in use and
    XLA's code rounds every product (`_native_geometry`): the same bits."""
    if index is None and _native_geometry(world, kernels):
        return _rasterize_native(world, origin, cell, shape, inflate)
    per_index_cell = _cells_per_index_cell(cell)
    if index is not None and per_index_cell is not None:
        return _rasterize_by_index_cell(world, index, origin, cell, shape, inflate, per_index_cell)
    distance = signed_distance if index is None else partial(signed_distance_indexed, index=index)
    nx, ny, nz = (int(n) for n in shape)
    origin = jnp.asarray(origin, jnp.float32)
    cell = jnp.asarray(cell, jnp.float32)
    inflate = jnp.asarray(inflate, jnp.float32)
    jj, kk = jnp.meshgrid(jnp.arange(ny), jnp.arange(nz), indexing="ij")
    yz = jnp.stack([jj.ravel(), kk.ravel()], -1).astype(jnp.float32)

    def slab(i):
        idx = jnp.concatenate([jnp.full((ny * nz, 1), i, jnp.float32), yz], -1)
        pts = origin + (idx + 0.5) * cell
        sd = jax.vmap(lambda q: distance(world, p=q))(pts)
        return (sd < inflate).reshape(ny, nz)

    return jax.lax.map(slab, jnp.arange(nx, dtype=jnp.float32))


def _native_geometry(world: World, kernels: str) -> bool:
    """Whether the native kernels compute this world's distances (`_rasterize_native`, the
    nearest sample of `segment_obstacle_closest`): boxes and cylinders only, the component-wise
    formulas (`FLAT_PRIMITIVES`), and XLA's code rounding every product, as the kernels do."""
    return (
        world.capacity[2] == 0
        and FLAT_PRIMITIVES
        and native.use_native(kernels)
        and not native.xla_fuses_multiply_add()
    )


def _native_primitives(world: World):
    """The world's boxes and cylinders packed for the native kernels, their per-primitive
    constants computed as `_box` and `_cylinder` compute them (cos and sin by XLA):
    (box f32[..., NB, 8] centre, cos, sin, half size; box_mask; cyl f32[..., NC, 5] centre xy,
    radius, z centre, half height; cyl_mask)."""
    yaw = world.box_yaw
    box = jnp.concatenate(
        [world.box_center, jnp.cos(yaw)[..., None], jnp.sin(yaw)[..., None],
         0.5 * world.box_size], -1,
    )  # fmt: skip
    z0, z1 = world.cyl_z[..., 0], world.cyl_z[..., 1]
    cyl = jnp.concatenate(
        [world.cyl_center, world.cyl_radius[..., None],
         jnp.stack([0.5 * (z0 + z1), 0.5 * (z1 - z0)], -1)], -1,
    )  # fmt: skip
    return box, world.box_mask, cyl, world.cyl_mask


def _rasterize_native(world: World, origin, cell, shape, inflate) -> jax.Array:
    """`rasterize` of boxes and cylinders by `native.rasterize`."""
    box, box_mask, cyl, cyl_mask = _native_primitives(world)
    origin = jnp.asarray(origin, jnp.float32)
    return native.rasterize(origin, box, box_mask, cyl, cyl_mask, cell, inflate, shape, FAR)


def _cells_per_index_cell(cell) -> int | None:
    """r when an index cell is exactly r x r x r grid cells of the static edge ``cell``."""
    if not isinstance(cell, int | float):
        return None
    r = round(INDEX_CELL / cell)
    return r if r >= 1 and abs(r * cell - INDEX_CELL) < 1e-9 else None


def _rasterize_by_index_cell(world, index, origin, cell, shape, inflate, r: int):
    """`rasterize` through ``index`` when each index cell holds r³ grid cells: the candidates
    are gathered once per index cell and every grid-cell centre inside it (the same points as
    `rasterize` computes) is evaluated against them; an inexact index cell falls back to every
    primitive (a while loop of 0 or 1 rounds per index cell, as in `signed_distance_indexed`).
    Index cells past the grid are evaluated and cropped."""
    nx, ny, nz = (int(n) for n in shape)
    gx, gy, gz = index.exact.shape
    origin = jnp.asarray(origin, jnp.float32)
    cell_f = jnp.asarray(cell, jnp.float32)
    inflate = jnp.asarray(inflate, jnp.float32)
    a, b, c = jnp.meshgrid(jnp.arange(r), jnp.arange(r), jnp.arange(r), indexing="ij")
    sub = jnp.stack([a.ravel(), b.ravel(), c.ravel()], -1).astype(jnp.float32)  # [r³, 3]
    jj, kk = jnp.meshgrid(jnp.arange(gy), jnp.arange(gz), indexing="ij")
    jj, kk = jj.ravel(), kk.ravel()
    fields = ("box", "box_ok", "cyl", "cyl_ok", "ell", "ell_ok")

    def index_cell(i, j, k):
        at = (i, j, k)
        slots = tuple(getattr(index, f)[at] for f in fields)
        idx = jnp.stack([i, j, k]).astype(jnp.float32) * r + sub
        pts = origin + (idx + 0.5) * cell_f
        sd = jax.vmap(lambda q: jnp.min(_kind_primitives(world, slots, q)[0]))(pts)

        def exhaustive(state):
            _, _, rounds = state
            # not loop-invariant to XLA (a hoisted body would run for every cell)
            q = pts * (1.0 + 0.0 * rounds.astype(pts.dtype))
            return jnp.array(True), jax.vmap(lambda x: signed_distance(world, x))(q), rounds + 1

        state = (index.exact[at], sd, jnp.int32(0))
        sd = jax.lax.while_loop(lambda st: ~st[0], exhaustive, state)[1]
        return sd < inflate  # [r³]

    def slab(i):
        occ = jax.vmap(index_cell, (None, 0, 0))(i, jj, kk).reshape(gy, gz, r, r, r)
        return occ.transpose(2, 0, 3, 1, 4).reshape(r, gy * r, gz * r)

    occ = jax.lax.map(slab, jnp.arange(gx, dtype=jnp.int32)).reshape(gx * r, gy * r, gz * r)
    return occ[:nx, :ny, :nz]


def grid_shape_for_bounds(bounds, cell: float = 0.5) -> tuple[int, int, int]:
    """Smallest grid shape of ``cell``-sized voxels covering ``bounds`` from its minimum."""
    b = np.asarray(bounds, np.float64)
    ext = b[1] - b[0]
    return tuple(int(math.ceil(x / cell - 1e-6)) for x in ext)
