"""Obstacle worlds: padded primitives, JSON files, validation, exact geometry, scenario generators.

A ``World`` (see ``types.World``) holds three fixed-capacity primitive kinds, each with a mask:

* boxes: centre, full edge lengths, yaw about +z (``box_size`` is measured before the yaw);
* vertical finite cylinders: axis (x, y), radius, (zmin, zmax), caps are flat discs;
* axis-aligned ellipsoids: centre, semi-axes (a, b, c).

Padding entries have ``mask == False`` and are parked at ``PAD_CENTER`` (1e4 m) with unit sizes,
so every formula stays finite on them; they are then replaced by ``FAR`` before any reduction.
Every capacity is at least 1 (a requested 0 becomes 1) so reductions never see empty arrays.

Geometry (``signed_distance``, ``nearest_obstacle_point``, ``segment_obstacle_closest``,
``rasterize``) is written for one world and one point/segment; jit, vmap and grad it freely.
Values and gradients are finite everywhere, including box centres, cylinder axes and ellipsoid
centres. The signed distance of the world is the minimum over valid primitives; it is exact
outside the union and, inside, it is the (negative) depth into the deepest containing primitive
(the usual union-of-SDFs approximation where primitives overlap). With no valid primitive it is
``FAR`` (1e6) and the nearest point is the far placeholder ``p + (FAR, 0, 0)``.

Ellipsoid distance is exact up to float32 round-off: the nearest point solves Eberly's 1-D root
``sum_i (e_i y_i / (u + e_i^2 - e_min^2))^2 = 1`` on ``u > 0`` (``u = t + e_min^2`` in Eberly's
notation, which keeps relative precision near the centre) by safeguarded Newton iterations on
``1/sqrt(S(u)) - 1`` (linear for a sphere), inside the bracket ``[lo, hi]`` derived below; the
degenerate case (point inside on the plane of the smallest axis, no root) is handled in closed
form. The root is ``stop_gradient``-ed and the distance is ``|p - x*|``, whose gradient is the
exact one by the envelope theorem (gradients w.r.t. ellipsoid radii are therefore not provided).

Host-side work (construction, JSON, ``validate_world``, generators) is plain NumPy (float64 for
checks, float32 for the stored arrays); nothing there compiles.

Generators are deterministic: an int seed (or a JAX PRNG key, whose key data is used as the seed
words) feeds ``numpy.random.default_rng([salt, *seed_words])`` with a per-generator salt. Each
generator has a fixed capacity (``SCENARIO_CAPACITY``), so any batch of its worlds stacks without
padding and a sweep compiles once. ``SCENARIO_GRID`` gives a planner grid (0.5 m cells) covering
each generator's bounds from ``known_grid_origin(world)``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax.types import World, pytree_dataclass

FAR = 1e6  # distance reported when no valid primitive exists; far-away placeholder offset
PAD_CENTER = 1e4  # where padding primitives are parked
_TINY = 1e-30
_ELL_ITERS = 12  # safeguarded Newton iterations for the ellipsoid root
_ELL_UNROLL = 4  # fori_loop unroll of those iterations

# --------------------------------------------------------------------------------------------
# Construction
# --------------------------------------------------------------------------------------------


def _is_number(x) -> bool:
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool)


def _finite32(x) -> bool:
    """A number that float32 holds as a finite value (an int beyond float range is not)."""
    try:
        return abs(float(x)) <= float(np.finfo(np.float32).max)  # False for nan
    except OverflowError:
        return False


def _numbers(value, n: int, field: str, kind: str = "finite") -> list[float]:
    """``value`` as ``n`` floats; ``kind`` is 'finite' or 'positive'. Raises naming ``field``."""
    msg = f"{field} must be {n} {kind} numbers, got {value!r}"
    if hasattr(value, "__array__") and not isinstance(value, list | tuple):
        value = np.asarray(value).tolist()
    if not isinstance(value, list | tuple) or len(value) != n:
        raise ValueError(msg)
    if not all(_is_number(v) and _finite32(v) for v in value):
        raise ValueError(msg)
    out = [float(v) for v in value]
    if kind == "positive" and not all(v > 0 for v in out):
        raise ValueError(msg)
    return out


def _number(value, field: str, kind: str = "finite") -> float:
    msg = f"{field} must be a {kind} number, got {value!r}"
    if hasattr(value, "__array__") and np.ndim(value) == 0:
        value = np.asarray(value).item()
    if not _is_number(value) or not _finite32(value):
        raise ValueError(msg)
    if kind == "positive" and not float(value) > 0:
        raise ValueError(msg)
    return float(value)


def _check_keys(d, field: str, required: set[str], optional: set[str] = frozenset()) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"{field} must be an object with keys {sorted(required | optional)}")
    missing = required - set(d)
    if missing:
        raise ValueError(f"{field} is missing {sorted(missing)}")
    unknown = set(d) - required - set(optional)
    if unknown:
        raise ValueError(f"{field} has unknown key(s) {sorted(unknown)}")


def _list(value, field: str) -> list:
    if hasattr(value, "__array__") and not isinstance(value, list | tuple):
        value = np.asarray(value).tolist()
    if not isinstance(value, list | tuple):
        raise ValueError(f"{field} must be a list")
    return list(value)


def _parse_boxes(boxes) -> list[tuple[list[float], list[float], float]]:
    out = []
    for i, b in enumerate(_list(boxes, "boxes")):
        f = f"boxes[{i}]"
        _check_keys(b, f, {"center", "size"}, {"yaw"})
        out.append(
            (
                _numbers(b["center"], 3, f"{f}.center"),
                _numbers(b["size"], 3, f"{f}.size", "positive"),
                _number(b.get("yaw", 0.0), f"{f}.yaw"),
            )
        )
    return out


def _parse_cylinders(cyls) -> list[tuple[list[float], float, list[float]]]:
    out = []
    for i, c in enumerate(_list(cyls, "cylinders")):
        f = f"cylinders[{i}]"
        _check_keys(c, f, {"center", "radius", "z"})
        z = _numbers(c["z"], 2, f"{f}.z")
        if not z[0] < z[1]:
            raise ValueError(f"{f}.z must be [zmin, zmax] with zmin < zmax, got {c['z']!r}")
        out.append(
            (
                _numbers(c["center"], 2, f"{f}.center"),
                _number(c["radius"], f"{f}.radius", "positive"),
                z,
            )
        )
    return out


def _parse_ellipsoids(ells) -> list[tuple[list[float], list[float]]]:
    out = []
    for i, e in enumerate(_list(ells, "ellipsoids")):
        f = f"ellipsoids[{i}]"
        _check_keys(e, f, {"center", "radii"})
        out.append(
            (
                _numbers(e["center"], 3, f"{f}.center"),
                _numbers(e["radii"], 3, f"{f}.radii", "positive"),
            )
        )
    return out


def _parse_bounds(bounds) -> list[list[float]]:
    msg = (
        "bounds must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] (finite, min < max), "
        f"got {bounds!r}"
    )
    if hasattr(bounds, "__array__") and not isinstance(bounds, list | tuple):
        bounds = np.asarray(bounds).tolist()
    if not isinstance(bounds, list | tuple) or len(bounds) != 2:
        raise ValueError(msg)
    try:
        lo = _numbers(bounds[0], 3, "bounds[0]")
        hi = _numbers(bounds[1], 3, "bounds[1]")
    except ValueError:
        raise ValueError(msg) from None
    if not all(a < b for a, b in zip(lo, hi, strict=True)):
        raise ValueError(msg)
    return [lo, hi]


def _parse_starts(starts) -> list[list[float]]:
    starts = _list(starts, "starts")
    if not starts:
        raise ValueError("starts must be a non-empty list of [x, y, z] (one per drone)")
    return [_numbers(s, 3, f"starts[{i}]") for i, s in enumerate(starts)]


def _capacity(capacity, counts: tuple[int, int, int]) -> tuple[int, int, int]:
    if capacity is None:
        return tuple(max(1, n) for n in counts)
    if len(capacity) != 3 or not all(isinstance(c, int | np.integer) for c in capacity):
        raise ValueError(f"capacity must be (NB, NC, NE) integers, got {capacity!r}")
    for name, cap, n in zip(("boxes", "cylinders", "ellipsoids"), capacity, counts, strict=True):
        if cap < n:
            raise ValueError(f"capacity for {name} is {cap} but the world has {n}")
    return tuple(max(1, int(c)) for c in capacity)


def _pad_block(values: np.ndarray, cap: int, pad_row) -> np.ndarray:
    out = np.empty((cap, *np.shape(pad_row)), np.float32)
    out[...] = pad_row
    out[: len(values)] = values
    return out


_PAD = dict(
    box_center=np.full(3, PAD_CENTER), box_size=np.ones(3), box_yaw=0.0,
    cyl_center=np.full(2, PAD_CENTER), cyl_radius=1.0,
    cyl_z=np.array([PAD_CENTER - 1, PAD_CENTER + 1]),
    ell_center=np.full(3, PAD_CENTER), ell_radii=np.ones(3),
)  # fmt: skip


def make_world(
    *,
    boxes: Sequence[dict] = (),
    cylinders: Sequence[dict] = (),
    ellipsoids: Sequence[dict] = (),
    bounds,
    starts,
    goal,
    capacity: tuple[int, int, int] | None = None,
) -> World:
    """A ``World`` from plain lists of dicts in the JSON file format (see ``save_world``).

    ``capacity=(NB, NC, NE)`` pads each kind to a fixed count (default: exactly what is given,
    at least 1). Field errors raise ``ValueError`` naming the field; geometric checks (starts
    inside obstacles, ...) are ``validate_world``'s job.
    """
    bx, cy, el = _parse_boxes(boxes), _parse_cylinders(cylinders), _parse_ellipsoids(ellipsoids)
    bnd = _parse_bounds(bounds)
    st = _parse_starts(starts)
    gl = _numbers(goal, 3, "goal")
    nb, nc, ne = _capacity(capacity, (len(bx), len(cy), len(el)))

    def block(rows, cap, name, width):
        arr = np.asarray(rows, np.float64).reshape(len(rows), *width)
        return _pad_block(arr, cap, _PAD[name])

    w = dict(
        box_center=block([b[0] for b in bx], nb, "box_center", (3,)),
        box_size=block([b[1] for b in bx], nb, "box_size", (3,)),
        box_yaw=block([b[2] for b in bx], nb, "box_yaw", ()),
        box_mask=np.arange(nb) < len(bx),
        cyl_center=block([c[0] for c in cy], nc, "cyl_center", (2,)),
        cyl_radius=block([c[1] for c in cy], nc, "cyl_radius", ()),
        cyl_z=block([c[2] for c in cy], nc, "cyl_z", (2,)),
        cyl_mask=np.arange(nc) < len(cy),
        ell_center=block([e[0] for e in el], ne, "ell_center", (3,)),
        ell_radii=block([e[1] for e in el], ne, "ell_radii", (3,)),
        ell_mask=np.arange(ne) < len(el),
        bounds=np.asarray(bnd, np.float32),
        starts=np.asarray(st, np.float32),
        goal=np.asarray(gl, np.float32),
    )
    return World(**{k: jnp.asarray(v) for k, v in w.items()})


def world_capacity(world: World) -> tuple[int, int, int]:
    """(NB, NC, NE) of an unbatched or batched world."""
    return (world.box_mask.shape[-1], world.cyl_mask.shape[-1], world.ell_mask.shape[-1])


def pad_world(world: World, capacity: tuple[int, int, int]) -> World:
    """Pad an unbatched world to a larger ``capacity`` (never shrinks)."""
    nb, nc, ne = world_capacity(world)
    tb, tc, te = capacity
    if tb < nb or tc < nc or te < ne:
        raise ValueError(f"cannot pad capacity {(nb, nc, ne)} down to {tuple(capacity)}")

    def pad(x, cap, row):
        x = np.asarray(x)
        if x.shape[0] == cap:
            return jnp.asarray(x)
        extra = np.empty((cap - x.shape[0], *x.shape[1:]), x.dtype)
        extra[...] = row
        return jnp.asarray(np.concatenate([x, extra]))

    changes = {}
    for name, cap in [("box", tb), ("cyl", tc), ("ell", te)]:
        for f in [f for f in _PAD if f.startswith(name)] + [f"{name}_mask"]:
            row = False if f.endswith("mask") else _PAD[f]
            changes[f] = pad(getattr(world, f), cap, row)
    return World(**{**{k: getattr(world, k) for k in _fields()}, **changes})


def _fields() -> list[str]:
    return list(World.__dataclass_fields__)


def stack_worlds(worlds: Sequence[World]) -> World:
    """Stack unbatched worlds along a new leading axis, padding to the largest capacity.

    All worlds must have the same number of agents (``ValueError`` otherwise).
    """
    worlds = list(worlds)
    if not worlds:
        raise ValueError("stack_worlds needs at least one world")
    for i, w in enumerate(worlds):
        if np.ndim(w.starts) != 2:
            raise ValueError(f"stack_worlds: worlds[{i}] is already batched")
    counts = {w.n_agents for w in worlds}
    if len(counts) != 1:
        raise ValueError(
            f"stack_worlds: all worlds must have the same agent count, got {sorted(counts)}"
        )
    caps = np.max([world_capacity(w) for w in worlds], axis=0)
    cap = tuple(int(c) for c in caps)
    padded = [pad_world(w, cap) for w in worlds]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *padded)


def world_at(batched: World, i: int) -> World:
    """The ``i``-th world of a stacked batch."""
    return jax.tree_util.tree_map(lambda x: x[i], batched)


def unstack_worlds(batched: World) -> list[World]:
    """Inverse of ``stack_worlds`` (padding is kept)."""
    return [world_at(batched, i) for i in range(batched.starts.shape[0])]


# --------------------------------------------------------------------------------------------
# JSON
# --------------------------------------------------------------------------------------------


def _f32_to_py(x) -> float:
    """Shortest decimal that reads back as the same float32 (exact double as a fallback)."""
    x32 = np.float32(x)
    short = float(str(x32))
    return short if np.float32(short) == x32 else float(x32)


def _vec_py(v) -> list[float]:
    return [_f32_to_py(x) for x in np.asarray(v).reshape(-1)]


def world_to_dict(world: World) -> dict:
    """The JSON-file dict of an unbatched world (valid primitives only)."""
    if np.ndim(world.starts) != 2:
        raise ValueError("world_to_dict needs an unbatched world (use world_at)")
    w = {k: np.asarray(getattr(world, k)) for k in _fields()}
    boxes = [
        {
            "center": _vec_py(w["box_center"][i]),
            "size": _vec_py(w["box_size"][i]),
            "yaw": _f32_to_py(w["box_yaw"][i]),
        }
        for i in np.flatnonzero(w["box_mask"])
    ]
    cylinders = [
        {
            "center": _vec_py(w["cyl_center"][i]),
            "radius": _f32_to_py(w["cyl_radius"][i]),
            "z": _vec_py(w["cyl_z"][i]),
        }
        for i in np.flatnonzero(w["cyl_mask"])
    ]
    ellipsoids = [
        {"center": _vec_py(w["ell_center"][i]), "radii": _vec_py(w["ell_radii"][i])}
        for i in np.flatnonzero(w["ell_mask"])
    ]
    return {
        "bounds": [_vec_py(w["bounds"][0]), _vec_py(w["bounds"][1])],
        "boxes": boxes,
        "cylinders": cylinders,
        "ellipsoids": ellipsoids,
        "starts": [_vec_py(s) for s in w["starts"]],
        "goal": _vec_py(w["goal"]),
    }


_TOP_REQUIRED = {"bounds", "starts", "goal"}
_TOP_OPTIONAL = {"boxes", "cylinders", "ellipsoids"}


def world_from_dict(data, capacity: tuple[int, int, int] | None = None) -> World:
    """Parse a JSON-file dict; ``ValueError`` names the offending field."""
    _check_keys(data, "world file", _TOP_REQUIRED, _TOP_OPTIONAL)
    return make_world(
        boxes=data.get("boxes", []),
        cylinders=data.get("cylinders", []),
        ellipsoids=data.get("ellipsoids", []),
        bounds=data["bounds"],
        starts=data["starts"],
        goal=data["goal"],
        capacity=capacity,
    )


def save_world(world: World, path: str | Path) -> None:
    """Write ``world`` (unbatched) as JSON; only valid primitives are written. Format::

        {"bounds": [[xmin, ymin, zmin], [xmax, ymax, zmax]],
         "boxes": [{"center": [x, y, z], "size": [sx, sy, sz], "yaw": 0.0}],
         "cylinders": [{"center": [x, y], "radius": r, "z": [zmin, zmax]}],
         "ellipsoids": [{"center": [x, y, z], "radii": [a, b, c]}],
         "starts": [[x, y, z], ...], "goal": [x, y, z]}

    Numbers are the shortest decimals that read back as the same float32, so
    ``load_world(save_world(w))`` reproduces every valid entry bit for bit.
    """
    Path(path).write_text(json.dumps(world_to_dict(world), indent=1) + "\n")


def load_world(
    path: str | Path,
    *,
    capacity: tuple[int, int, int] | None = None,
    validate: bool = True,
    clearance: float = 0.3,
) -> World:
    """Read a world file (format in ``save_world``); checks fields and, by default,
    ``validate_world(world, clearance)``. Any problem raises ``ValueError`` naming it."""
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    try:
        world = world_from_dict(data, capacity)
        if validate:
            validate_world(world, clearance)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return world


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
    w = {k: np.asarray(getattr(world, k)) for k in _fields()}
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
# Validation
# --------------------------------------------------------------------------------------------


def validate_world(world: World, clearance: float = 0.3) -> World:
    """Raise ``ValueError`` naming the first problem of ``world`` (unbatched or batched).

    Checks: shapes; finite numbers; positive sizes/radii (padding included); cylinder zmin < zmax;
    bounds min < max; starts and goal inside bounds; goal and every start at signed distance
    >= ``clearance`` from every obstacle; no two starts closer than ``clearance``. NumPy only.
    """
    if np.ndim(world.starts) == 3:
        for i in range(world.starts.shape[0]):
            try:
                validate_world(world_at(world, i), clearance)
            except ValueError as e:
                raise ValueError(f"world[{i}]: {e}") from None
        return world
    w = {k: np.asarray(getattr(world, k)) for k in _fields()}
    nb, nc, ne = w["box_mask"].shape[0], w["cyl_mask"].shape[0], w["ell_mask"].shape[0]
    shapes = dict(
        box_center=(nb, 3), box_size=(nb, 3), box_yaw=(nb,), cyl_center=(nc, 2), cyl_radius=(nc,),
        cyl_z=(nc, 2), ell_center=(ne, 3), ell_radii=(ne, 3), bounds=(2, 3), goal=(3,),
    )  # fmt: skip
    for k, shape in shapes.items():
        if w[k].shape != shape:
            raise ValueError(f"World.{k} has shape {w[k].shape}, expected {shape}")
    if w["starts"].ndim != 2 or w["starts"].shape[1] != 3 or w["starts"].shape[0] < 1:
        raise ValueError(f"World.starts has shape {w['starts'].shape}, expected (M >= 1, 3)")
    for k in shapes.keys() | {"starts"}:
        bad = ~np.isfinite(w[k])
        if bad.any():
            raise ValueError(f"World.{k} has non-finite values at {np.argwhere(bad).tolist()}")
    for k, label in [("box_size", "boxes[{}].size"), ("cyl_radius", "cylinders[{}].radius"),
                     ("ell_radii", "ellipsoids[{}].radii")]:  # fmt: skip
        bad = np.flatnonzero((w[k] <= 0).reshape(w[k].shape[0], -1).any(-1))
        if bad.size:
            raise ValueError(
                f"{label.format(bad[0])} must be positive, got {w[k][bad[0]].tolist()}"
            )
    bad = np.flatnonzero(w["cyl_z"][:, 0] >= w["cyl_z"][:, 1])
    if bad.size:
        raise ValueError(f"cylinders[{bad[0]}].z must be [zmin, zmax] with zmin < zmax")
    lo, hi = w["bounds"].astype(np.float64)
    if not np.all(lo < hi):
        raise ValueError(f"bounds min {lo.tolist()} must be < max {hi.tolist()} on every axis")
    pts = np.concatenate([w["starts"], w["goal"][None]]).astype(np.float64)
    names = [f"starts[{i}]" for i in range(len(w["starts"]))] + ["goal"]
    for name, p in zip(names, pts, strict=True):
        if np.any(p < lo) or np.any(p > hi):
            raise ValueError(
                f"{name} = {p.tolist()} is outside bounds {[lo.tolist(), hi.tolist()]}"
            )
    per = np_primitive_distances(world, pts)
    for kind, label in [("box", "boxes"), ("cylinder", "cylinders"), ("ellipsoid", "ellipsoids")]:
        d = per[kind]
        valid_idx = np.flatnonzero(
            w[{"box": "box_mask", "cylinder": "cyl_mask", "ellipsoid": "ell_mask"}[kind]]
        )
        for j, name in enumerate(names):
            if d.shape[1] and d[j].min() < clearance:
                k = int(np.argmin(d[j]))
                what = "is inside or within" if name == "goal" else "overlaps an obstacle: within"
                raise ValueError(
                    f"{name} = {pts[j].tolist()} {what} clearance {clearance} m of "
                    f"{label}[{valid_idx[k]}] (signed distance {d[j, k]:.3f} m)"
                )
    s = w["starts"].astype(np.float64)
    if len(s) > 1:
        dist = np.linalg.norm(s[:, None] - s[None], axis=-1)
        np.fill_diagonal(dist, np.inf)
        i, j = np.unravel_index(np.argmin(dist), dist.shape)
        if dist[i, j] < clearance:
            i, j = min(i, j), max(i, j)
            raise ValueError(
                f"starts[{i}] and starts[{j}] are {dist[i, j]:.3f} m apart "
                f"(< clearance {clearance} m)"
            )
    return world


# --------------------------------------------------------------------------------------------
# JAX geometry
# --------------------------------------------------------------------------------------------


def _safe_norm(v):
    sq = jnp.sum(v * v, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _sign(x):
    return jnp.where(x >= 0, 1.0, -1.0)


def _box(p, c, size, yaw):
    """(signed distance, nearest surface point) of one yawed box."""
    cs, sn = jnp.cos(yaw), jnp.sin(yaw)
    d = p - c
    q = jnp.stack([cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1], d[2]])
    h = 0.5 * size
    e = jnp.abs(q) - h
    emax = jnp.max(e)
    sd = _safe_norm(jnp.maximum(e, 0.0)) + jnp.minimum(emax, 0.0)
    face = jnp.where(jnp.arange(3) == jnp.argmax(e), _sign(q) * h, q)
    loc = jnp.where(emax > 0, jnp.clip(q, -h, h), face)
    pt = jnp.stack([cs * loc[0] - sn * loc[1], sn * loc[0] + cs * loc[1], loc[2]]) + c
    return sd, pt


def _cylinder(p, c, r, z):
    """(signed distance, nearest surface point) of one vertical finite cylinder."""
    dxy = p[:2] - c
    rho = _safe_norm(dxy)
    zc, hz = 0.5 * (z[0] + z[1]), 0.5 * (z[1] - z[0])
    dz = p[2] - zc
    er, ez = rho - r, jnp.abs(dz) - hz
    emax = jnp.maximum(er, ez)
    sd = _safe_norm(jnp.stack([jnp.maximum(er, 0.0), jnp.maximum(ez, 0.0)])) + jnp.minimum(
        emax, 0.0
    )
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
    dist = _safe_norm(d - x)
    inside = jnp.sum((d / radii) ** 2) < 1.0
    return jnp.where(inside, -dist, dist), c + x


def _primitives(world: World, p):
    """Signed distances [K] (FAR where masked) and nearest points [K, 3] over all primitives."""
    p = jnp.asarray(p, jnp.float32)
    sb, pb = jax.vmap(_box, (None, 0, 0, 0))(p, world.box_center, world.box_size, world.box_yaw)
    sc, pc = jax.vmap(_cylinder, (None, 0, 0, 0))(
        p, world.cyl_center, world.cyl_radius, world.cyl_z
    )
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
INDEX_SLOTS = 8  # candidate slots per primitive kind and cell (at most the kind's capacity)
_INDEX_MARGIN = 0.01  # m: bounds widened by far more than float32 round-off of the distances


@pytree_dataclass
class GeometryIndex:
    """Candidate primitives of one world per cell of a regular grid (`geometry_index`).

    origin         f32[3]          min corner of the grid; cell (i, j, k) spans
                                   [origin + (i, j, k) * cell, + cell), cell = ``INDEX_CELL``
    box, cyl, ell  int32[G.., S]   candidate indices of each kind, ascending (S slots per kind)
    box_ok, ...    bool[G.., S]    the slot holds a candidate
    exact          bool[Gx,Gy,Gz]  every primitive that can be nearest a point of the cell is a
                                   candidate (False where a kind has more than S)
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
    lb = _safe_norm(jnp.maximum(jnp.abs(c - centre) - outer - half, 0.0)) - _INDEX_MARGIN
    ub = _safe_norm(jnp.maximum(jnp.abs(c - centre) + half - inner, 0.0)) + _INDEX_MARGIN
    min_ub = jnp.min(jnp.where(valid, ub, jnp.inf))
    return valid & (lb <= min_ub)


def index_shape(bounds_shape: tuple[int, int, int], grid_cell: float) -> tuple[int, int, int]:
    """Index grid covering a planner grid of ``bounds_shape`` cells of ``grid_cell`` m."""
    return tuple(int(math.ceil(n * grid_cell / INDEX_CELL - 1e-6)) for n in bounds_shape)


def geometry_index(world: World, origin, shape: tuple[int, int, int]) -> GeometryIndex:
    """Candidate index of ``world`` over ``shape`` (static) cells of ``INDEX_CELL`` m from
    ``origin`` f32[3]. Queries outside it, or in a cell that is not ``exact``, fall back to all
    primitives, so the indexed queries equal the exhaustive ones everywhere."""
    origin = jnp.asarray(origin, jnp.float32)
    nb, nc, ne = world_capacity(world)
    slots = [min(INDEX_SLOTS, n) for n in (nb, nc, ne)]
    centre, outer, inner, valid = _primitive_boxes(world)
    half = jnp.float32(0.5 * INDEX_CELL)
    nx, ny, nz = (int(n) for n in shape)
    jj, kk = jnp.meshgrid(jnp.arange(ny), jnp.arange(nz), indexing="ij")
    yz = jnp.stack([jj.ravel(), kk.ravel()], -1).astype(jnp.float32)

    def cell(c):
        cand = _cell_candidates(centre, outer, inner, valid, c, half)
        out, exact = [], jnp.array(True)
        for flags, n_slots in zip(jnp.split(cand, [nb, nb + nc]), slots, strict=True):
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
    nb, nc, ne = world_capacity(world)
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
    world: World, a, b, n_samples: int = 32, n_refine: int = 4
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(w3, w4, distance) for the segment a→b (the paper's virtual agents).

    w3 is the obstacle point nearest the segment, w4 the segment point nearest w3 (the
    projection of w3, clamped to the segment), distance = signed_distance(world, w4) (<= 0 when
    the segment enters an obstacle; then w3 is the surface point of the primitive entered deepest).
    Method: ``n_samples`` uniform samples (static), the one of least signed distance is refined by
    ``n_refine`` alternating projections (nearest obstacle point, back onto the segment), which
    never increase the distance outside obstacles. Degenerate a == b gives w4 = a.
    """
    a = jnp.asarray(a, jnp.float32)
    b = jnp.asarray(b, jnp.float32)
    ab = b - a
    len2 = jnp.dot(ab, ab)
    ts = jnp.linspace(0.0, 1.0, max(int(n_samples), 2), dtype=jnp.float32)
    samples = a + ts[:, None] * ab
    sds = jax.vmap(lambda s: signed_distance(world, s))(samples)
    s0 = samples[jnp.argmin(sds)]

    def refine(_, s):
        w3, _ = nearest_obstacle_point(world, s)
        return _project_to_segment(w3, a, ab, len2)

    s = jax.lax.fori_loop(0, n_refine, refine, s0)
    s = jnp.where(signed_distance(world, s) <= jnp.min(sds), s, s0)
    w3, _ = nearest_obstacle_point(world, s)
    w4 = _project_to_segment(w3, a, ab, len2)
    return w3, w4, signed_distance(world, w4)


def known_grid_origin(world: World) -> jax.Array:
    """Origin (minimum corner) of the known-map grid: the world's bounds minimum."""
    return world.bounds[..., 0, :]


def rasterize(
    world: World, origin, cell, shape: tuple[int, int, int], inflate, index: GeometryIndex = None
) -> jax.Array:
    """bool[X, Y, Z]: cell (i, j, k) is occupied when the signed distance at its centre
    ``origin + (idx + 0.5) * cell`` is < ``inflate``. ``shape`` is static; one x-slab at a time.
    With a `geometry_index` of the world the distances run through it: the same occupancy
    (tested; only a centre within float32 rounding of ``inflate`` could differ), about 8x fewer
    primitive evaluations on the pillar field."""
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


def grid_shape_for_bounds(bounds, cell: float = 0.5) -> tuple[int, int, int]:
    """Smallest grid shape of ``cell``-sized voxels covering ``bounds`` from its minimum."""
    b = np.asarray(bounds, np.float64)
    ext = b[1] - b[0]
    return tuple(int(math.ceil(x / cell - 1e-6)) for x in ext)


# --------------------------------------------------------------------------------------------
# Scenario generators (host-side NumPy, deterministic)
# --------------------------------------------------------------------------------------------

TALL_Z = (-50.0, 50.0)  # "infinitely tall" obstacles span this z range
CLUSTER_SPACING = 2.75  # start lattice spacing (m), about tau = 3
CLUSTER_JITTER = 0.25  # uniform jitter of each start (m, per horizontal axis)
CLUSTER_Z_JITTER = 0.2


def _seed_words(seed) -> list[int]:
    if hasattr(seed, "dtype") and jax.dtypes.issubdtype(seed.dtype, jax.dtypes.prng_key):
        seed = jax.random.key_data(seed)
    if _is_number(seed) or (isinstance(seed, np.ndarray | jax.Array) and np.ndim(seed) == 0):
        value = int(seed) if _is_number(seed) else int(np.asarray(seed))
        if value < 0:
            raise ValueError(f"seed must be a non-negative integer or a JAX PRNG key, got {seed!r}")
        return [value]
    arr = np.asarray(seed)
    if arr.ndim != 1 or arr.dtype.kind not in "ui":
        raise ValueError(f"seed must be a non-negative integer or one JAX PRNG key, got {seed!r}")
    return [int(v) for v in arr.astype(np.uint32)]


def _rng(seed, salt: int) -> np.random.Generator:
    return np.random.default_rng([salt, *_seed_words(seed)])


START_FORMATIONS = ("planar", "cluster3d")


def _cluster(rng, n: int, center, z: float, spacing: float) -> np.ndarray:
    """``n`` starts on a jittered lattice centred at ``center`` (x, y): ceil(sqrt(n)) columns
    across y, rows along x."""
    if not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n_agents must be an integer >= 1, got {n!r}")
    ncol = int(math.ceil(math.sqrt(n)))
    nrow = int(math.ceil(n / ncol))
    idx = np.arange(n)
    row, col = idx // ncol, idx % ncol
    x = center[0] + (row - (nrow - 1) / 2) * spacing
    y = center[1] + (col - (ncol - 1) / 2) * spacing
    jit = rng.uniform(-CLUSTER_JITTER, CLUSTER_JITTER, (n, 2))
    zz = z + rng.uniform(-CLUSTER_Z_JITTER, CLUSTER_Z_JITTER, n)
    return np.stack([x + jit[:, 0], y + jit[:, 1], zz], -1)


def bcc_offsets(n: int, spacing: float) -> np.ndarray:
    """The ``n`` points of a body-centred cubic lattice (nearest-neighbour distance
    ``spacing``) nearest its body centre at the origin, within one cell height (|z| ≤ a/2,
    cube edge a = 2 spacing / √3): f32[n, 3] offsets. For n = 9: the centre and the 8
    corners of a cube of edge a (3.18 m at spacing 2.75), every drone ``spacing`` from the
    centre; vertical extent ±a/2."""
    a = 2.0 * spacing / math.sqrt(3.0)
    k = int(math.ceil(math.sqrt(n))) + 1
    grid = np.arange(-k, k + 1, dtype=np.float64)
    gx, gy = np.meshgrid(grid, grid, indexing="ij")
    centres = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], -1) * a
    corners = [
        np.stack([gx.ravel() + 0.5, gy.ravel() + 0.5, np.full(gx.size, z)], -1) * a
        for z in (-0.5, 0.5)
    ]
    pts = np.concatenate([centres, *corners])
    d = np.round(np.linalg.norm(pts, axis=1), 9)
    order = np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0], d))  # by distance, ties by position
    return pts[order[:n]]


def start_cluster(rng, n: int, center, z: float, spacing: float, formation: str = "planar"):
    """Starts f64[n, 3] of a generated scenario around (center, z).

    "planar": the jittered horizontal lattice of `_cluster` (3 x 3 for 9 drones, the
    default). "cluster3d": `bcc_offsets` (a 3D cluster, the same nearest-neighbour spacing),
    each start jittered as the planar one (±0.25 m horizontally, ±0.2 m vertically).
    """
    if formation == "planar":
        return _cluster(rng, n, center, z, spacing)
    if formation != "cluster3d":
        raise ValueError(f"formation {formation!r}; allowed: {list(START_FORMATIONS)}")
    if not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n_agents must be an integer >= 1, got {n!r}")
    off = bcc_offsets(int(n), spacing)
    jit = rng.uniform(-CLUSTER_JITTER, CLUSTER_JITTER, (n, 2))
    zz = rng.uniform(-CLUSTER_Z_JITTER, CLUSTER_Z_JITTER, n)
    return np.stack([center[0] + off[:, 0] + jit[:, 0], center[1] + off[:, 1] + jit[:, 1],
                     z + off[:, 2] + zz], -1)  # fmt: skip


def cluster_half_height(formation: str, spacing: float = CLUSTER_SPACING) -> float:
    """Largest |z - z_centre| of a formation's starts (m), jitter included."""
    half = spacing / math.sqrt(3.0) if formation == "cluster3d" else 0.0
    return half + CLUSTER_Z_JITTER


def _tall_box(x, y, sx, sy, yaw) -> dict:
    return {
        "center": [x, y, 0.5 * (TALL_Z[0] + TALL_Z[1])],
        "size": [sx, sy, TALL_Z[1] - TALL_Z[0]],
        "yaw": yaw,
    }


def _tall_cylinder(x, y, r) -> dict:
    return {"center": [x, y], "radius": r, "z": list(TALL_Z)}


WALL_BOUNDS = [[0.0, -16.0, 0.0], [40.0, 16.0, 6.0]]
PILLARS_BOUNDS = [[0.0, -16.0, 0.0], [56.0, 16.0, 6.0]]
FOREST_BOUNDS = [[0.0, -16.0, 0.0], [56.0, 16.0, 14.0]]
NOMINAL_ALTITUDE = 3.0  # flight altitude of the infinitely-tall-obstacle scenarios (m)


def _single_obstacle_world(rng, n_agents, spacing, obstacle_fn, formation="planar"):
    """Start cluster ~10 m before an obstacle at x ~ 20, goal ~10 m after it; the straight line
    from the start centroid to the goal crosses the obstacle near its middle."""
    x_obs = 20.0 + rng.uniform(-1.0, 1.0)
    xs = x_obs - 10.0 + rng.uniform(-0.5, 0.5)
    xg = x_obs + 10.0 + rng.uniform(-0.5, 0.5)
    ys, yg = rng.uniform(-2.5, 2.5, 2)
    y_line = ys + (yg - ys) * (x_obs - xs) / (xg - xs)
    obstacle = obstacle_fn(rng, x_obs, y_line)
    z = NOMINAL_ALTITUDE
    starts = start_cluster(rng, n_agents, (xs, ys), z, spacing, formation)
    goal = [xg, yg, z]
    return obstacle, starts, goal


WALL_CAPACITY = (1, 1, 1)


def wall(
    seed, n_agents: int = 9, spacing: float = CLUSTER_SPACING, formation: str = "planar"
) -> World:
    """Experiment 1: one infinitely tall 5 m x 0.5 m wall (5 m across the flight direction,
    yaw in ±0.2 rad, centre within ±1 m of the start→goal line) at x ≈ 20 ± 1, start cluster
    ≈ 10 m before it, goal ≈ 10 m after it, lateral offsets in ±2.5 m. Altitude 3 m.
    ``formation``: the start cluster's shape (`start_cluster`)."""
    rng = _rng(seed, 101)

    def obstacle(rng, x, y_line):
        return _tall_box(x, y_line + rng.uniform(-1.0, 1.0), 0.5, 5.0, rng.uniform(-0.2, 0.2))

    box, starts, goal = _single_obstacle_world(rng, n_agents, spacing, obstacle, formation)
    w = make_world(
        boxes=[box], bounds=WALL_BOUNDS, starts=starts, goal=goal, capacity=WALL_CAPACITY
    )
    return validate_world(w)


PILLAR_SIDE = 2.5 / math.sqrt(2.0)  # square cuboid of 2.5 m diagonal


def pillar(
    seed, n_agents: int = 6, spacing: float = CLUSTER_SPACING, formation: str = "planar"
) -> World:
    """Ablation: one infinitely tall square cuboid of 2.5 m diagonal (1.77 m side, random yaw),
    centre within ±0.4 m of the start→goal line; layout otherwise as ``wall``."""
    rng = _rng(seed, 202)

    def obstacle(rng, x, y_line):
        return _tall_box(
            x,
            y_line + rng.uniform(-0.4, 0.4),
            PILLAR_SIDE,
            PILLAR_SIDE,
            rng.uniform(0, math.pi / 2),
        )

    box, starts, goal = _single_obstacle_world(rng, n_agents, spacing, obstacle, formation)
    w = make_world(
        boxes=[box], bounds=WALL_BOUNDS, starts=starts, goal=goal, capacity=WALL_CAPACITY
    )
    return validate_world(w)


PILLARS_CAPACITY = (64, 64, 1)
PILLARS_FIELD_X = (12.0, 42.0)  # depth of the obstacle field (obstacle centres)
PILLARS_FIELD_Y = (-15.0, 15.0)
PILLARS_LATTICE = 5.2  # layout "lattice": centre spacing of the hexagonal lattice (m)
PILLARS_JITTER = 0.5  # layout "lattice": uniform jitter of each centre (m, per axis)
PILLARS_MIN_GAP = 2.5  # layout "random": minimum gap between bounding circles (m)
PILLARS_DARTS = 4000  # layout "random": candidate centres thrown (saturates the field)
PILLAR_DIAGONAL = 2.0
PILLARS_LAYOUTS = ("random", "lattice")


def _add_pillar(rng, cx, cy, boxes: list, cylinders: list) -> None:
    """A 2 m-diagonal obstacle at (cx, cy): a square cuboid (random yaw) or a cylinder, 50/50."""
    if rng.uniform() < 0.5:
        side = PILLAR_DIAGONAL / math.sqrt(2.0)
        boxes.append(_tall_box(cx, cy, side, side, rng.uniform(0.0, math.pi / 2)))
    else:
        cylinders.append(_tall_cylinder(cx, cy, PILLAR_DIAGONAL / 2.0))


def _lattice_pillars(rng, boxes: list, cylinders: list) -> None:
    """Jittered hexagonal lattice (5.2 m spacing, ±0.5 m jitter, random phase)."""
    s = PILLARS_LATTICE
    dx = s * math.sqrt(3.0) / 2.0
    phase = rng.uniform(0.0, 1.0, 2) * np.array([dx, s])
    x = PILLARS_FIELD_X[0] + phase[0] * 0.25
    row = 0
    while x <= PILLARS_FIELD_X[1]:
        y = PILLARS_FIELD_Y[0] + (phase[1] + 0.5 * s * (row % 2)) % s
        while y <= PILLARS_FIELD_Y[1]:
            cx, cy = np.array([x, y]) + rng.uniform(-PILLARS_JITTER, PILLARS_JITTER, 2)
            _add_pillar(rng, cx, cy, boxes, cylinders)
            y += s
        x += dx
        row += 1


def poisson_disk_centres(rng, min_distance: float, n_darts: int, x_range, y_range, cap: int):
    """Random sequential (dart-throwing) Poisson-disk sample: ``n_darts`` uniform candidates
    in the rectangle, each kept when at least ``min_distance`` from every kept one, at most
    ``cap`` kept. f64[n, 2]."""
    darts = rng.uniform([x_range[0], y_range[0]], [x_range[1], y_range[1]], (n_darts, 2))
    kept = np.empty((cap, 2))
    n = 0
    for p in darts:
        if n == cap:
            break
        if n == 0 or np.min(np.sum((kept[:n] - p) ** 2, axis=1)) >= min_distance**2:
            kept[n] = p
            n += 1
    return kept[:n]


def pillars(
    seed, n_agents: int = 9, spacing: float = CLUSTER_SPACING, formation: str = "planar",
    layout: str = "random",
) -> World:  # fmt: skip
    """Experiment 2: a field of infinitely tall obstacles of 2 m diagonal, half square cuboids
    (1.414 m side, random yaw) and half cylinders (2 m diameter), over x ∈ [12, 42],
    y ∈ [-15, 15]. Start cluster at x ≈ 5.5, goal at x ∈ [47, 52]; lateral offsets in ±6 m;
    altitude 3 m.

    layout "random" (default; the paper's "randomly placed ... ~3 m apart"): centres by
    dart-throwing Poisson-disk sampling (`poisson_disk_centres`, 4000 darts, which saturates
    the field) with bounding circles at least 2.5 m apart (so every edge-to-edge gap is
    >= 2.5 m). We read "~3 m apart" as the gap to the nearest neighbour, the space a drone
    flies through, being about 3 m: measured over seeds 0-99 (docs/results/pillars_gaps.md,
    `python -m goflock_jax.studies.pillars_gaps`), 32-40 obstacles (median 35), exact
    nearest-neighbour edge-to-edge gaps 2.50-5.41 m, median 2.87 m, mean 2.98 m, 89 % in
    2.5-3.5 m. layout "lattice": the jittered hexagonal lattice of earlier versions (5.2 m
    spacing, ±0.5 m jitter, random phase; docs/results/pillars_gaps_lattice.md).
    """
    if layout not in PILLARS_LAYOUTS:
        raise ValueError(f"layout {layout!r}; allowed: {list(PILLARS_LAYOUTS)}")
    rng = _rng(seed, 303)
    boxes, cylinders = [], []
    if layout == "lattice":
        _lattice_pillars(rng, boxes, cylinders)
    else:
        centres = poisson_disk_centres(
            _rng(seed, 304), PILLAR_DIAGONAL + PILLARS_MIN_GAP, PILLARS_DARTS,
            PILLARS_FIELD_X, PILLARS_FIELD_Y, min(PILLARS_CAPACITY[:2]),
        )  # fmt: skip
        for cx, cy in centres:
            _add_pillar(rng, cx, cy, boxes, cylinders)
    z = NOMINAL_ALTITUDE
    starts = start_cluster(rng, n_agents, (5.5, rng.uniform(-6.0, 6.0)), z, spacing, formation)
    goal = [rng.uniform(47.0, 52.0), rng.uniform(-6.0, 6.0), z]
    w = make_world(
        boxes=boxes, cylinders=cylinders, bounds=PILLARS_BOUNDS, starts=starts, goal=goal,
        capacity=PILLARS_CAPACITY,
    )  # fmt: skip
    return validate_world(w)


FOREST_CAPACITY = (1, 48, 72)
FOREST_AREA_X = (8.0, 48.0)  # 40 m deep ...
FOREST_AREA_Y = (-15.0, 15.0)  # ... by 30 m wide
FOREST_LATTICE = 7.0  # tree centre spacing of the jittered hexagonal lattice (m)
FOREST_JITTER = 0.8
FOREST_MIN_GAP = 1.5  # minimum canopy bounding-circle gap between trees (m)
FOREST_BUSHES = 20
FOREST_ALTITUDE = (3.0, 12.0)
CANOPY_MIN_Z = 4.0  # ellipsoids centred above this are canopies (below: bushes)


def forest(
    seed, layout: int = 0, n_agents: int = 9, spacing: float = CLUSTER_SPACING,
    formation: str = "planar",
) -> World:  # fmt: skip
    """Forest (realistic-environment test). ``layout`` (int >= 0; the paper uses two) fixes the
    trees and bushes, ``seed`` the start cluster and goal.

    Trees on a jittered hexagonal lattice (7 m spacing, ±0.8 m jitter, random phase) over
    x ∈ [8, 48], y ∈ [-15, 15]: trunk cylinder (radius 0.15-0.35 m, from z = -0.5 up to the
    canopy centre), canopy ellipsoid (horizontal radii 1.2-2.5 m, vertical 1.5-3 m, centred
    6-11 m high), canopy bounding circles at least 1.5 m apart. 20 bushes (ellipsoids, radii
    0.5-1.5 m horizontal, 0.5-1.2 m vertical, centre at 0.3 x the vertical radius) away from
    trunks. Ground: a 200 m x 200 m x 1 m box with its top at z = 0. Measured (layouts 0-3):
    28-31 trees, canopy cover 24-26 % of the 30 m x 40 m area (vertical projection), gaps
    between Delaunay-neighbour canopies median ≈ 3.2 m, ≈ 87 % of them in 2.5-5 m, a few
    under 2 m (nearest-neighbour gaps 1.7-4.2 m). Start cluster at x ≈ 4, goal at
    x ∈ [51, 53], lateral offsets in ±8 m, altitudes drawn in [3.2, 11.8] (cluster) and
    [3, 12] (goal).
    """
    if not isinstance(layout, int | np.integer) or layout < 0:
        raise ValueError(f"layout must be an integer >= 0, got {layout!r}")
    lrng = np.random.default_rng([404, int(layout)])
    s = FOREST_LATTICE
    dx = s * math.sqrt(3.0) / 2.0
    phase = lrng.uniform(0.0, 1.0, 2) * np.array([dx, s])
    trees = []  # (x, y, a, b, c, zc, trunk radius)
    x = FOREST_AREA_X[0] + 1.2 + phase[0] * 0.3
    row = 0
    while x <= FOREST_AREA_X[1] - 1.2 and len(trees) < FOREST_CAPACITY[1]:
        y = FOREST_AREA_Y[0] + (phase[1] + 0.5 * s * (row % 2)) % s
        while y <= FOREST_AREA_Y[1] and len(trees) < FOREST_CAPACITY[1]:
            for _ in range(50):
                a, b = lrng.uniform(1.2, 2.5, 2)
                cx, cy = np.array([x, y]) + lrng.uniform(-FOREST_JITTER, FOREST_JITTER, 2)
                cx = float(np.clip(cx, FOREST_AREA_X[0] + a, FOREST_AREA_X[1] - a))
                big = max(a, b)
                if all(
                    math.hypot(cx - t[0], cy - t[1]) - big - max(t[2], t[3]) >= FOREST_MIN_GAP
                    for t in trees
                ):
                    c = lrng.uniform(1.5, 3.0)
                    trees.append(
                        (cx, cy, a, b, c, lrng.uniform(6.0, 11.0), lrng.uniform(0.15, 0.35))
                    )
                    break
            y += s
        x += dx
        row += 1
    bushes = []
    for _ in range(2000):
        if len(bushes) >= FOREST_BUSHES:
            break
        bx = lrng.uniform(FOREST_AREA_X[0] + 1.0, FOREST_AREA_X[1] - 1.0)
        by = lrng.uniform(*FOREST_AREA_Y)
        ba, bb = lrng.uniform(0.5, 1.5, 2)
        bc = lrng.uniform(0.5, 1.2)
        if all(math.hypot(bx - t[0], by - t[1]) > t[6] + max(ba, bb) + 0.5 for t in trees):
            bushes.append((bx, by, ba, bb, bc))
    cylinders = [{"center": [t[0], t[1]], "radius": t[6], "z": [-0.5, t[5]]} for t in trees]
    ellipsoids = [{"center": [t[0], t[1], t[5]], "radii": [t[2], t[3], t[4]]} for t in trees]
    ellipsoids += [
        {"center": [b[0], b[1], 0.3 * b[4]], "radii": [b[2], b[3], b[4]]} for b in bushes
    ]
    ground = {"center": [28.0, 0.0, -0.5], "size": [200.0, 200.0, 1.0], "yaw": 0.0}

    rng = _rng(seed, 405)
    half = cluster_half_height(formation, spacing)  # the start cluster stays in [3, 12] m
    z0 = rng.uniform(FOREST_ALTITUDE[0] + half, FOREST_ALTITUDE[1] - half)
    starts = start_cluster(rng, n_agents, (4.0, rng.uniform(-8.0, 8.0)), z0, spacing, formation)
    goal = [rng.uniform(51.0, 53.0), rng.uniform(-8.0, 8.0), rng.uniform(*FOREST_ALTITUDE)]
    w = make_world(
        boxes=[ground], cylinders=cylinders, ellipsoids=ellipsoids, bounds=FOREST_BOUNDS,
        starts=starts, goal=goal, capacity=FOREST_CAPACITY,
    )  # fmt: skip
    return validate_world(w)


SCENARIOS: dict[str, Callable[..., World]] = {
    "wall": wall,
    "pillar": pillar,
    "pillars": pillars,
    "forest": forest,
}
SCENARIO_CAPACITY = {
    "wall": WALL_CAPACITY,
    "pillar": WALL_CAPACITY,
    "pillars": PILLARS_CAPACITY,
    "forest": FOREST_CAPACITY,
}
SCENARIO_BOUNDS = {
    "wall": WALL_BOUNDS,
    "pillar": WALL_BOUNDS,
    "pillars": PILLARS_BOUNDS,
    "forest": FOREST_BOUNDS,
}
SCENARIO_GRID = {name: grid_shape_for_bounds(b, 0.5) for name, b in SCENARIO_BOUNDS.items()}


def scenario_batch(name: str, seeds: Sequence, **kwargs) -> World:
    """``stack_worlds([SCENARIOS[name](s, **kwargs) for s in seeds])`` (fixed capacity)."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; known: {list(SCENARIOS)}")
    return stack_worlds([SCENARIOS[name](s, **kwargs) for s in seeds])
