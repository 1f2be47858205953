"""Obstacle worlds on the host: construction, padding and stacking, JSON files, validation.

A ``World`` (see ``types.World``) holds three fixed-capacity primitive kinds, each with a mask:

* boxes: centre, full edge lengths, yaw about +z (``box_size`` is measured before the yaw);
* vertical finite cylinders: axis (x, y), radius, (zmin, zmax), caps are flat discs;
* axis-aligned ellipsoids: centre, semi-axes (a, b, c).

Padding entries have ``mask == False`` and are parked at ``PAD_CENTER`` (1e4 m) with unit sizes,
so every formula of `geometry` stays finite on them; it replaces them by ``FAR`` before any
reduction. Every capacity is at least 1 (a requested 0 becomes 1) so reductions never see
empty arrays.

Everything here is plain NumPy (float64 for checks, float32 for the stored arrays); nothing
compiles. The exact geometry is `geometry`, the scenario generators `scenarios`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax import geometry
from goflock_jax.types import World

PAD_CENTER = 1e4  # where padding primitives are parked

# --------------------------------------------------------------------------------------------
# Construction
# --------------------------------------------------------------------------------------------


def is_number(x) -> bool:
    """A Python or NumPy real number (a bool is not)."""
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
    if not all(is_number(v) and _finite32(v) for v in value):
        raise ValueError(msg)
    out = [float(v) for v in value]
    if kind == "positive" and not all(v > 0 for v in out):
        raise ValueError(msg)
    return out


def _number(value, field: str, kind: str = "finite") -> float:
    msg = f"{field} must be a {kind} number, got {value!r}"
    if hasattr(value, "__array__") and np.ndim(value) == 0:
        value = np.asarray(value).item()
    if not is_number(value) or not _finite32(value):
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


def pad_world(world: World, capacity: tuple[int, int, int]) -> World:
    """Pad an unbatched world to a larger ``capacity`` (never shrinks)."""
    return World(**{k: jnp.asarray(v) for k, v in _padded_fields(world, capacity).items()})


def _padded_fields(world: World, capacity: tuple[int, int, int]) -> dict[str, np.ndarray]:
    """`pad_world`'s fields as NumPy arrays."""
    nb, nc, ne = world.capacity
    tb, tc, te = capacity
    if tb < nb or tc < nc or te < ne:
        raise ValueError(f"cannot pad capacity {(nb, nc, ne)} down to {tuple(capacity)}")

    def pad(x, cap, row):
        if x.shape[0] == cap:
            return x
        extra = np.empty((cap - x.shape[0], *x.shape[1:]), x.dtype)
        extra[...] = row
        return np.concatenate([x, extra])

    fields = {k: np.asarray(getattr(world, k)) for k in _fields()}
    for name, cap in [("box", tb), ("cyl", tc), ("ell", te)]:
        for f in [f for f in _PAD if f.startswith(name)] + [f"{name}_mask"]:
            row = False if f.endswith("mask") else _PAD[f]
            fields[f] = pad(fields[f], cap, row)
    return fields


CAPACITY_MULTIPLE = 8  # fit_capacity rounds up to this, so most chunks of a study share a compile


def fit_capacity(
    world: World, multiple: int = CAPACITY_MULTIPLE, drop_unused: bool = False
) -> World:
    """``world`` (unbatched or a stacked batch) without its trailing padding slots: each kind
    keeps the slots up to its last one valid in any world, rounded up to ``multiple`` (at most
    the capacity, at least 1). Padding evaluates to ``FAR`` and never wins a minimum, so every
    query returns the same values on fewer primitives (trajectories tested byte-identical);
    the exhaustive queries cost in proportion to the capacity. ``drop_unused``: a kind that no
    world uses keeps no slot at all (the pillars' padding ellipsoid cost as much as ~10 boxes
    per query), as long as some kind keeps one (a capacity of 0 is for the exact geometry
    queries only: see `drops_unused_kinds`). A traced world is returned as it is (its masks
    are not known)."""
    masks = (world.box_mask, world.cyl_mask, world.ell_mask)
    if any(isinstance(m, jax.core.Tracer) for m in masks):
        return world
    changes = {}
    used_kinds = [bool(np.any(np.asarray(m))) for m in masks]
    for kind, in_use in zip(("box", "cyl", "ell"), used_kinds, strict=True):
        mask = np.asarray(getattr(world, f"{kind}_mask"))
        cap = mask.shape[-1]
        used = np.nonzero(mask.reshape(-1, cap).any(0))[0]
        n = min(cap, max(1, -(-(int(used[-1]) + 1 if used.size else 1) // multiple) * multiple))
        if drop_unused and not in_use and any(used_kinds):
            n = 0
        if n < cap:
            lead = mask.ndim - 1  # batch axes before the slot axis
            for f in _fields():
                if f.startswith(f"{kind}_"):
                    x = getattr(world, f)
                    changes[f] = x[(slice(None),) * lead + (slice(0, n),)]
    if not changes:
        return world
    return World(**{**{k: getattr(world, k) for k in _fields()}, **changes})


def drops_unused_kinds(perception: str, dynamics: str) -> bool:
    """Whether a pipeline may run on worlds whose unused kinds have 0 slots (`fit_capacity`):
    the known map with the point mass or the quadrotor twin, which see the world only through
    the exact geometry queries (the depth renderer and MJX's contact model are built for at
    least one slot of each kind)."""
    return perception == "known" and dynamics != "mjx"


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
    caps = np.max([w.capacity for w in worlds], axis=0)
    cap = tuple(int(c) for c in caps)
    # stacked in NumPy, one transfer per field (jnp.stack of many small arrays costs ~16 ms per
    # world in dispatches)
    padded = [_padded_fields(w, cap) for w in worlds]
    return World(**{k: jnp.asarray(np.stack([p[k] for p in padded])) for k in _fields()})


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
    per = geometry.np_primitive_distances(world, pts)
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
