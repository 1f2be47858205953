"""Depth camera: pinhole model and analytic ray casting against the World's primitives.

Conventions
-----------
* Camera frame: the camera looks along +x, +y is left, +z is up. ``rotation`` (f32[3,3]) maps
  camera-frame vectors to world-frame vectors, ``position`` (f32[3]) is the optical centre.
* Image: row 0 is the TOP of the image, column 0 the LEFT; pixel rays pass through pixel
  centres, so for even sizes the image is symmetric about the optical axis (no ray is exactly +x).
* Depth values are z-depth along the optical axis (like a RealSense depth stream): hit distance
  along the ray times the ray's camera-frame x component. ``+inf`` means "no valid depth": no
  surface hit, a hit farther than ``far``, or a hit closer than ``near``. A surface closer than
  ``near`` still occludes what lies behind it (the pixel is +inf, as on a real stereo camera that
  cannot match at such short range), it is not "seen through".
* A ray starting inside a primitive reports the surface where it leaves it (the convention of
  MuJoCo's ``mj_ray``); a drone inside an obstacle has collided anyway.

Every primitive is intersected analytically in one generic form: in its local frame (yaw about z,
then a per-axis scale) it is the intersection of up to three slabs ``|x_i| <= h_i`` and the
quadric ``sum_i w_i x_i^2 <= 1``. A box is three slabs (no quadric), a vertical cylinder is one
z-slab and the quadric x^2 + y^2 <= 1 (scaled by the radius), an ellipsoid or a drone sphere is the
quadric alone. The ray's parameter interval is the intersection of the slab and quadric intervals.

Level cameras (``render_depth(..., level=True)``, used for the point-mass drones, whose camera
only turns about z): with the rays scaled to camera-frame x = 1 the ray parameter is the z-depth,
and a pixel's horizontal direction depends on its column only, its vertical one on its row only;
the slab and quadric terms are then computed per column and per row and combined per pixel (the
same test, ~4x less work; tested against ``mj_ray``). Primitives are intersected one at a time
in a loop that stops after the last one that survived culling; the level path runs one such
loop per kind (``KIND_*``) with the parts a kind cannot use left out (a cylinder's quadric per
column and its z slab per row, no slabs for ellipsoids and spheres): the same floats as the
generic test, ~30 % less render time in a forest.

Culling: only the ``Camera.max_primitives`` primitives nearest the camera (distance to the
primitive's bounding sphere; all types together, one ``lax.top_k``) are intersected, so the cost
per pixel does not grow with the world. Primitives that cannot produce a valid depth are dropped
before the selection and therefore never use a slot: bounding sphere entirely outside one of the
four side planes of the view frustum, or nearer point farther than the longest in-range ray
(``far`` divided by the smallest x component of a pixel ray). Primitives closer than ``near`` are
kept (they occlude). Culling therefore changes the image only when more than ``max_primitives``
primitives are in view and in range.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax.types import World

_TINY = 1e-30


@dataclasses.dataclass(frozen=True)
class Camera:
    """Static depth-camera configuration (hashable; pass as a static argument).

    fov_h, fov_v   full horizontal / vertical field of view (degrees); default RealSense D435
                   depth stream (87° x 58°)
    width, height  image size (pixels)
    near, far      valid z-depth range (m); outside it a pixel is +inf
    depth_noise_std0       a: constant part of the depth noise std (m)
    depth_noise_quadratic  b: std = a + b z^2 (1/m), the stereo-camera law (disparity error is
                   constant, so depth error grows with z^2; D435: b ~ 2-5e-3 /m)
    dropout_prob   probability that a valid pixel is reported invalid (+inf)
    max_primitives primitives intersected per image after culling; ``None`` = all of them
    """

    fov_h: float = 87.0
    fov_v: float = 58.0
    width: int = 64
    height: int = 48
    near: float = 0.2
    far: float = 10.0
    depth_noise_std0: float = 0.0
    depth_noise_quadratic: float = 0.0
    dropout_prob: float = 0.0
    max_primitives: int | None = 32

    def __post_init__(self):
        for name in ("fov_h", "fov_v"):
            v = getattr(self, name)
            if not 0.0 < v < 180.0:
                raise ValueError(f"Camera.{name} must be in (0, 180) degrees, got {v}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"Camera.{name} must be a positive integer, got {v}")
        if not 0.0 <= self.near < self.far:
            raise ValueError(f"Camera needs 0 <= near < far, got near={self.near} far={self.far}")
        if self.depth_noise_std0 < 0 or self.depth_noise_quadratic < 0:
            raise ValueError("Camera depth noise coefficients must be >= 0")
        if not 0.0 <= self.dropout_prob <= 1.0:
            raise ValueError(f"Camera.dropout_prob must be in [0, 1], got {self.dropout_prob}")
        if self.max_primitives is not None and self.max_primitives < 1:
            raise ValueError(
                f"Camera.max_primitives must be >= 1 or None, got {self.max_primitives}"
            )

    @property
    def tan_half_h(self) -> float:
        return math.tan(math.radians(self.fov_h) / 2)

    @property
    def tan_half_v(self) -> float:
        return math.tan(math.radians(self.fov_v) / 2)

    @property
    def max_ray_range(self) -> float:
        """Longest hit distance along any pixel ray that can still give a valid depth (m)."""
        return self.far * math.sqrt(1.0 + self.tan_half_h**2 + self.tan_half_v**2)


def _level_ray_parts(camera: Camera):
    """Camera-frame pixel rays scaled to x = 1, (1, y_col, z_row): y f64[W] (+y left),
    z f64[H] (+z up, row 0 at the top)."""
    u = (np.arange(camera.width, dtype=np.float64) + 0.5) / camera.width * 2.0 - 1.0
    v = (np.arange(camera.height, dtype=np.float64) + 0.5) / camera.height * 2.0 - 1.0
    return -u * camera.tan_half_h, -v * camera.tan_half_v


def _camera_rays_np(camera: Camera) -> np.ndarray:
    y, z = _level_ray_parts(camera)
    d = np.stack(
        np.broadcast_arrays(np.ones((camera.height, camera.width)), y[None, :], z[:, None]), axis=-1
    )
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def camera_rays(camera: Camera) -> jax.Array:
    """Unit ray directions f32[H,W,3] in the camera frame (+x forward, +y left, +z up)."""
    return jnp.asarray(_camera_rays_np(camera))


def yaw_pitch_rotation(yaw, pitch=0.0) -> jax.Array:
    """Camera-to-world rotation f32[3,3] of a camera with heading ``yaw`` (about +z) and
    ``pitch`` (about the camera's +y; positive pitch looks DOWN), no roll."""
    yaw = jnp.asarray(yaw, jnp.float32)
    pitch = jnp.asarray(pitch, jnp.float32)
    cy, sy, cp, sp = jnp.cos(yaw), jnp.sin(yaw), jnp.cos(pitch), jnp.sin(pitch)
    zero = jnp.zeros_like(cy)
    # Rz(yaw) @ Ry(pitch), written out.
    return jnp.stack(
        [
            jnp.stack([cy * cp, -sy, cy * sp]),
            jnp.stack([sy * cp, cy, sy * sp]),
            jnp.stack([-sp, zero, cp]),
        ]
    )


def _rotate(v, rotation):
    """``rotation @ v`` for v [..., 3], as exact float32 multiply-adds written per component
    (a matmul could run in TF32 on a GPU, which costs millimetres of depth; a reduction over
    the minor axis of 3 is slow on CPU)."""
    r = rotation
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return jnp.stack([r[i, 0] * x + r[i, 1] * y + r[i, 2] * z for i in range(3)], axis=-1)


# ---------------------------------------------------------------------------------------------
# Generic primitives

# Which parts of the generic form a primitive uses (the level camera's loops specialise on it).
KIND_BOX = 0  # three slabs, no quadric
KIND_CYLINDER = 1  # a z slab and a horizontal quadric (x and y slabs infinite, w_z = 0)
KIND_QUADRIC = 2  # the quadric alone (ellipsoids, drone spheres)


def _generic_primitives(world: World):
    """All of the world's primitives in generic form, concatenated boxes | cylinders | ellipsoids.

    Returns a dict of arrays with leading axis N: centre c[3], yaw cos/sin, inverse scale s[3],
    slab half sizes h[3] (scaled coordinates, inf = no slab), quadric weights w[3], bounding
    radius rad, mask, kind (``KIND_BOX`` / ``KIND_CYLINDER`` / ``KIND_QUADRIC``).
    """
    f32 = jnp.float32
    nb, nc, ne = world.box_mask.shape[0], world.cyl_mask.shape[0], world.ell_mask.shape[0]
    inf = jnp.inf

    box_c = world.box_center.astype(f32)
    box_h = 0.5 * world.box_size.astype(f32)
    box = dict(
        c=box_c,
        cos=jnp.cos(world.box_yaw.astype(f32)),
        sin=jnp.sin(world.box_yaw.astype(f32)),
        s=jnp.ones((nb, 3), f32),
        h=box_h,
        w=jnp.zeros((nb, 3), f32),
        rad=jnp.linalg.norm(box_h, axis=-1),
        mask=world.box_mask.astype(bool),
        kind=jnp.full((nb,), KIND_BOX, jnp.int32),
    )

    zlo, zhi = world.cyl_z[:, 0].astype(f32), world.cyl_z[:, 1].astype(f32)
    r = world.cyl_radius.astype(f32)
    hh = 0.5 * (zhi - zlo)
    cyl = dict(
        c=jnp.concatenate([world.cyl_center.astype(f32), (0.5 * (zlo + zhi))[:, None]], axis=-1),
        cos=jnp.ones((nc,), f32),
        sin=jnp.zeros((nc,), f32),
        s=jnp.stack([1.0 / r, 1.0 / r, jnp.ones_like(r)], axis=-1),
        h=jnp.stack([jnp.full_like(r, inf), jnp.full_like(r, inf), hh], axis=-1),
        w=jnp.tile(jnp.array([1.0, 1.0, 0.0], f32), (nc, 1)),
        rad=jnp.sqrt(r**2 + hh**2),
        mask=world.cyl_mask.astype(bool),
        kind=jnp.full((nc,), KIND_CYLINDER, jnp.int32),
    )

    radii = world.ell_radii.astype(f32)
    ell = dict(
        c=world.ell_center.astype(f32),
        cos=jnp.ones((ne,), f32),
        sin=jnp.zeros((ne,), f32),
        s=1.0 / radii,
        h=jnp.full((ne, 3), inf, f32),
        w=jnp.ones((ne, 3), f32),
        rad=jnp.max(radii, axis=-1),
        mask=world.ell_mask.astype(bool),
        kind=jnp.full((ne,), KIND_QUADRIC, jnp.int32),
    )
    return {k: jnp.concatenate([box[k], cyl[k], ell[k]], axis=0) for k in box}


def _sphere_primitives(centers, radius, mask):
    k = centers.shape[0]
    f32 = jnp.float32
    r = jnp.broadcast_to(jnp.asarray(radius, f32), (k,))
    return dict(
        c=centers.astype(f32),
        cos=jnp.ones((k,), f32),
        sin=jnp.zeros((k,), f32),
        s=jnp.tile((1.0 / r)[:, None], (1, 3)),
        h=jnp.full((k, 3), jnp.inf, f32),
        w=jnp.ones((k, 3), f32),
        rad=r,
        mask=jnp.ones((k,), bool) if mask is None else mask.astype(bool),
        kind=jnp.full((k,), KIND_QUADRIC, jnp.int32),
    )


def _cull(prims, camera: Camera, position, rotation):
    """Keep the ``max_primitives`` nearest primitives that can be seen (see module docstring)."""
    n = prims["mask"].shape[0]
    rel = prims["c"] - position
    dist = jnp.linalg.norm(rel, axis=-1) - prims["rad"]
    cc = _rotate(rel, rotation.T)  # centres in the camera frame
    th, tv = camera.tan_half_h, camera.tan_half_v
    nh, nv = math.sqrt(1 + th * th), math.sqrt(1 + tv * tv)
    outside = (
        ((cc[:, 1] - th * cc[:, 0]) / nh > prims["rad"])
        | ((-cc[:, 1] - th * cc[:, 0]) / nh > prims["rad"])
        | ((cc[:, 2] - tv * cc[:, 0]) / nv > prims["rad"])
        | ((-cc[:, 2] - tv * cc[:, 0]) / nv > prims["rad"])
    )
    usable = prims["mask"] & ~outside & (dist <= camera.max_ray_range)
    if camera.max_primitives is None or camera.max_primitives >= n:
        return {**prims, "mask": usable}
    key = jnp.where(usable, dist, jnp.inf)
    neg, idx = jax.lax.top_k(-key, camera.max_primitives)
    sel = {k: v[idx] for k, v in prims.items()}
    sel["mask"] = jnp.isfinite(neg)
    return sel


def _loop_by_kind(prims, kernels, init):
    """Running minimum of ``kernels[kind](one primitive) -> f32[...]`` over the masked-in
    primitives, one at a time (the per-pixel working set stays in cache); they are sorted by
    kind and each kind's loop stops after its last one."""
    n_kinds = len(kernels)
    key = jnp.where(prims["mask"], prims["kind"], n_kinds)
    order = jnp.argsort(key, stable=True)
    prims = {name: v[order] for name, v in prims.items()}
    t, start = init, jnp.int32(0)
    for kind, hit_t in enumerate(kernels):
        end = start + jnp.sum(key == kind, dtype=jnp.int32)

        def body(state, hit_t=hit_t):
            k, tmin = state
            one = {name: v[k] for name, v in prims.items()}
            return k + 1, jnp.minimum(tmin, hit_t(one))

        t = jax.lax.while_loop(lambda st, end=end: st[0] < end, body, (start, t))[1]
        start = end
    return t


def _loop_primitives(prims, hit_t, init):
    """``_loop_by_kind`` with the one ``hit_t`` for every kind."""
    return _loop_by_kind({**prims, "kind": jnp.zeros_like(prims["kind"])}, [hit_t], init)


def _intersect(prims, origin, dirs, mode: str | None = None):
    """First hit distance t f32[P] along unit rays ``dirs`` f32[P,3] from ``origin`` f32[3]
    (+inf where no primitive is hit at t >= 0).

    ``mode`` "scan": a loop over the masked-in primitives keeping a running minimum (the [P]
    working set stays in cache: about 2x faster on CPU, and masked-out slots cost nothing);
    "vector": all [P,K] pairs at once (one wide kernel, meant for GPUs). Default: "scan" on the
    CPU backend, "vector" elsewhere.
    """
    if mode is None:
        mode = "scan" if jax.default_backend() == "cpu" else "vector"
    k = prims["mask"].shape[0]
    if mode == "vector" or k <= 1:
        return _intersect_block(prims, origin, dirs)

    def hit_t(one):
        return _intersect_block({name: v[None] for name, v in one.items()}, origin, dirs)

    return _loop_primitives(prims, hit_t, jnp.full(dirs.shape[:1], jnp.inf, jnp.float32))


def _intersect_level(prims, origin, cos_yaw, sin_yaw, camera: Camera):
    """Z-depth of the first hit f32[H,W] (+inf: none) for a LEVEL camera (rotation = a yaw
    about +z only), by the same slab-and-quadric test as ``_intersect_block``.

    With the rays scaled to camera-frame x = 1 the ray parameter is the z-depth itself, and
    since the camera and every primitive turn about z only, the horizontal direction of a pixel
    ray depends on its column alone and the vertical one on its row alone: the x/y slabs and
    the horizontal quadric terms are computed per column [W], the z slab and vertical terms per
    row [H], and only their combination per pixel.
    """
    y_col, z_row = (jnp.asarray(a, jnp.float32) for a in _level_ray_parts(camera))
    ex = cos_yaw - sin_yaw * y_col  # world direction, per column [W]
    ey = sin_yaw + cos_yaw * y_col

    def local(one):
        cos, sin, (sx, sy_, sz) = one["cos"], one["sin"], one["s"]
        rel = origin - one["c"]
        ox = (cos * rel[0] + sin * rel[1]) * sx
        oy = (-sin * rel[0] + cos * rel[1]) * sy_
        oz = rel[2] * sz
        dx = ((cos * ex + sin * ey) * sx)[None, :]  # [1,W]
        dy = ((-sin * ex + cos * ey) * sy_)[None, :]
        dz = (z_row * sz)[:, None]  # [H,1]
        return (ox, oy, oz), (dx, dy, dz), tuple(one["h"]), tuple(one["w"])

    def generic(one):
        return _local_hit_t(*local(one))

    # The same floats as `generic` for the kind, with the parts that cannot matter left out: a
    # cylinder's infinite x/y slabs are (-inf, inf) and its quadric ignores z (w_z = 0, so the
    # z terms add exact zeros): quadric per column, z slab per row. A quadric-only primitive
    # has no finite slab.
    def cylinder(one):
        (ox, oy, oz), (dx, dy, dz), h, w = local(one)
        q_hit, lo, hi = _quadric_interval((ox, oy, oz), (dx, dy, 0.0), w)  # [1,W]
        z0, z1 = _slab(oz, dz, h[2])  # [H,1]
        return _first_hit(q_hit, jnp.maximum(z0, lo), jnp.minimum(z1, hi))

    def quadric(one):
        o, d, _, w = local(one)
        return _first_hit(*_quadric_interval(o, d, w))

    init = jnp.full((camera.height, camera.width), jnp.inf, jnp.float32)
    # Indexed by kind: KIND_BOX = 0, KIND_CYLINDER = 1, KIND_QUADRIC = 2.
    return _loop_by_kind(prims, [generic, cylinder, quadric], init)


def _intersect_block(prims, origin, dirs):
    """``_intersect`` for all [P,K] pairs at once, written per component on [P,K] arrays (no
    reductions over the xyz axis) so that XLA can fuse it."""
    k = prims["mask"].shape[0]
    if k == 0:
        return jnp.full(dirs.shape[:1], jnp.inf, jnp.float32)
    cos, sin = prims["cos"], prims["sin"]
    sx, sy, sz = (prims["s"][:, i] for i in range(3))
    hx, hy, hz = (prims["h"][:, i] for i in range(3))
    wx, wy, wz = (prims["w"][:, i] for i in range(3))

    # Local frame: translate, rotate by -yaw about z, scale per axis.
    rel = origin - prims["c"]  # [K,3]
    ox = (cos * rel[:, 0] + sin * rel[:, 1]) * sx
    oy = (-sin * rel[:, 0] + cos * rel[:, 1]) * sy
    oz = rel[:, 2] * sz
    ux, uy, uz = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]  # [P,1]
    dx = (cos * ux + sin * uy) * sx  # [P,K]
    dy = (-sin * ux + cos * uy) * sy
    dz = uz * sz

    t = _local_hit_t((ox, oy, oz), (dx, dy, dz), (hx, hy, hz), (wx, wy, wz))
    return jnp.min(jnp.where(prims["mask"], t, jnp.inf), axis=-1)


def _slab(o, d, h):
    """Ray-parameter interval of the slab |o + t d| <= h (h = inf: no slab)."""
    inv = 1.0 / jnp.where(jnp.abs(d) < _TINY, jnp.where(d < 0, -_TINY, _TINY), d)
    t1 = (-h - o) * inv
    t2 = (h - o) * inv
    return jnp.minimum(t1, t2), jnp.maximum(t1, t2)


def _quadric_interval(o, d, w):
    """(hit bool, t_lo, t_hi) of rays o + t d inside the quadric sum w_i x_i^2 <= 1 (tuples
    of broadcastable per-axis arrays; w = 0: everywhere, an infinite interval)."""
    (ox, oy, oz), (dx, dy, dz), (wx, wy, wz) = o, d, w
    a = wx * dx * dx + wy * dy * dy + wz * dz * dz
    b = wx * ox * dx + wy * oy * dy + wz * oz * dz
    c = wx * ox * ox + wy * oy * oy + wz * oz * oz - 1.0
    a_ok = a > 1e-12
    a_safe = jnp.where(a_ok, a, 1.0)
    m = b / a_safe
    fx, fy, fz = ox - m * dx, oy - m * dy, oz - m * dz  # line point nearest the centre
    disc = a_safe * (1.0 - (wx * fx * fx + wy * fy * fy + wz * fz * fz))  # = b^2 - ac, stably
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    q = -(b + jnp.where(b >= 0, sq, -sq))
    q_ok = jnp.abs(q) > 0
    ta = q / a_safe
    tb = jnp.where(q_ok, c / jnp.where(q_ok, q, 1.0), ta)
    q_hit = jnp.where(a_ok, disc >= 0, c <= 0)
    lo = jnp.where(a_ok, jnp.minimum(ta, tb), -jnp.inf)
    hi = jnp.where(a_ok, jnp.maximum(ta, tb), jnp.inf)
    return q_hit, lo, hi


def _first_hit(q_hit, t0, t1):
    """First t >= 0 of the interval [t0, t1] (+inf: empty, behind, or no quadric hit)."""
    hit = q_hit & (t0 <= t1) & (t1 >= 0)
    return jnp.where(hit, jnp.where(t0 >= 0, t0, t1), jnp.inf)


def _local_hit_t(o, d, h, w):
    """First hit parameter t >= 0 (+inf: none) of rays o + t d in a primitive's local frame
    (tuples of broadcastable per-axis arrays): intersection of the slabs |x_i| <= h_i and the
    quadric sum w_i x_i^2 <= 1 (boxes: w = 0, always inside). A ray starting inside reports
    where it leaves."""
    (ox, oy, oz), (dx, dy, dz) = o, d
    ax0, ax1 = _slab(ox, dx, h[0])
    ay0, ay1 = _slab(oy, dy, h[1])
    az0, az1 = _slab(oz, dz, h[2])
    s0 = jnp.maximum(jnp.maximum(ax0, ay0), az0)
    s1 = jnp.minimum(jnp.minimum(ax1, ay1), az1)
    q_hit, lo, hi = _quadric_interval(o, d, w)
    return _first_hit(q_hit, jnp.maximum(s0, lo), jnp.minimum(s1, hi))


def _z_image(t_flat, camera: Camera, valid_range=True):
    rays = _camera_rays_np(camera)
    z = t_flat.reshape(camera.height, camera.width) * jnp.asarray(rays[..., 0])
    if valid_range:
        z = jnp.where((z >= camera.near) & (z <= camera.far), z, jnp.inf)
    return z


def world_rays(camera: Camera, rotation) -> jax.Array:
    """Unit ray directions f32[H,W,3] in the world frame."""
    return _rotate(camera_rays(camera), jnp.asarray(rotation, jnp.float32))


def render_depth(
    world: World,
    camera: Camera,
    position,
    rotation,
    others=None,
    other_radius=0.15,
    others_mask=None,
    level: bool = False,
) -> jax.Array:
    """Z-depth image f32[H,W] of ``world`` seen from ``position`` with ``rotation`` (camera to
    world); +inf where there is no valid depth (see module docstring).

    others        optional f32[K,3] centres of other drones, drawn as spheres of radius
                  ``other_radius`` (the "visible" mode; never culled)
    others_mask   optional bool[K]; False entries are not drawn (e.g. the drone itself)
    level         static: the caller promises that ``rotation`` is a yaw about +z only (a level
                  camera, e.g. ``yaw_pitch_rotation(yaw)``); uses the column/row-separable
                  intersection on CPU (same image to float rounding, ~2x faster)
    """
    position = jnp.asarray(position, jnp.float32)
    rotation = jnp.asarray(rotation, jnp.float32)
    prims = _cull(_generic_primitives(world), camera, position, rotation)
    if others is not None:
        extra = _sphere_primitives(jnp.asarray(others, jnp.float32), other_radius, others_mask)
        prims = {k: jnp.concatenate([prims[k], extra[k]], axis=0) for k in prims}
    if level and jax.default_backend() == "cpu":
        z = _intersect_level(prims, position, rotation[0, 0], rotation[1, 0], camera)
        return jnp.where((z >= camera.near) & (z <= camera.far), z, jnp.inf)
    dirs = world_rays(camera, rotation).reshape(-1, 3)
    return _z_image(_intersect(prims, position, dirs), camera)


def mask_drones(depth, camera: Camera, position, rotation, others, radius=0.15, others_mask=None):
    """The "masked" mode: pixels whose ray meets one of the ``others`` spheres no farther than
    the depth in ``depth`` become +inf (the drone is removed from the image, as a real drone
    would do with its neighbours' known poses).

    Use it on an image rendered WITH the drones (``render_depth(..., others=...)``): the obstacle
    parts hidden behind a drone are then lost, as on a real drone. On an image rendered without
    drones it removes the pixels where a drone would have been in front of the obstacle.
    A drone nearer than ``near`` still hides what is behind it (those pixels are +inf anyway).
    """
    position = jnp.asarray(position, jnp.float32)
    rotation = jnp.asarray(rotation, jnp.float32)
    spheres = _sphere_primitives(jnp.asarray(others, jnp.float32), radius, others_mask)
    dirs = world_rays(camera, rotation).reshape(-1, 3)
    z_drone = _z_image(_intersect(spheres, position, dirs), camera, valid_range=False)
    hidden = z_drone <= depth * (1.0 + 1e-5) + 1e-5
    return jnp.where(hidden, jnp.inf, depth)


def render_depth_noisy(world: World, camera: Camera, position, rotation, key, **kwargs):
    """``render_depth`` followed by the camera's noise model (``apply_depth_noise``).

    Pose noise is the caller's business: pass a noisy ``position`` / ``rotation`` here and keep
    the true pose for the map (or the other way round, depending on what is being modelled).
    """
    depth = render_depth(world, camera, position, rotation, **kwargs)
    return apply_depth_noise(depth, camera, key)


def apply_depth_noise(depth, camera: Camera, key) -> jax.Array:
    """Gaussian z-depth noise with std ``a + b z^2`` and independent per-pixel dropout (+inf).

    Noisy values that leave [near, far] become +inf (the camera reports them invalid). Never
    produces NaN; +inf pixels stay +inf.
    """
    k_noise, k_drop = jax.random.split(key)
    valid = jnp.isfinite(depth)
    z = jnp.where(valid, depth, 0.0)
    std = camera.depth_noise_std0 + camera.depth_noise_quadratic * z * z
    z = z + std * jax.random.normal(k_noise, depth.shape, depth.dtype)
    keep = valid & (z >= camera.near) & (z <= camera.far)
    if camera.dropout_prob > 0:
        keep = keep & (jax.random.uniform(k_drop, depth.shape) >= camera.dropout_prob)
    return jnp.where(keep, z, jnp.inf)


def depth_to_points(depth, camera: Camera, position, rotation):
    """Back-project a z-depth image: world points f32[H,W,3] and validity bool[H,W] (finite and
    within [near, far]); invalid pixels get the camera position as their point."""
    rays = jnp.asarray(_camera_rays_np(camera))
    valid = jnp.isfinite(depth) & (depth >= camera.near) & (depth <= camera.far)
    t = jnp.where(valid, depth, 0.0) / rays[..., 0]
    dirs = _rotate(rays, jnp.asarray(rotation, jnp.float32))
    return jnp.asarray(position, jnp.float32) + t[..., None] * dirs, valid
