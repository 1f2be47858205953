"""Helpers shared by several test files (the tests do not import each other)."""

from __future__ import annotations

import math

import numpy as np

from goflock_jax import world as world_lib
from goflock_jax.params import make_config, make_params
from goflock_jax.raycast_depth import Camera
from goflock_jax.types import World

# --------------------------------------------------------------------------------------------
# Raw World pytrees and independent float64 camera rays (raycast and occupancy tests)
# --------------------------------------------------------------------------------------------


def make_world(boxes=(), cyls=(), ells=(), pad=1):
    """World from lists of (centre, size, yaw[, mask]), (x, y, r, zmin, zmax[, mask]) and
    (centre, radii[, mask]); each type padded with ``pad`` masked-out entries."""

    def col(items, n, fn, dtype=np.float32):
        rows = [fn(it) for it in items] + [fn(None)] * pad
        return np.asarray(rows, dtype).reshape((len(items) + pad,) + n)

    boxes, cyls, ells = list(boxes), list(cyls), list(ells)
    return World(
        box_center=col(boxes, (3,), lambda b: b[0] if b else (0, 0, 0)),
        box_size=col(boxes, (3,), lambda b: b[1] if b else (1, 1, 1)),
        box_yaw=col(boxes, (), lambda b: b[2] if b else 0.0),
        box_mask=col(boxes, (), lambda b: (b[3] if len(b) > 3 else True) if b else False, bool),
        cyl_center=col(cyls, (2,), lambda c: c[:2] if c else (0, 0)),
        cyl_radius=col(cyls, (), lambda c: c[2] if c else 1.0),
        cyl_z=col(cyls, (2,), lambda c: c[3:5] if c else (0, 1)),
        cyl_mask=col(cyls, (), lambda c: (c[5] if len(c) > 5 else True) if c else False, bool),
        ell_center=col(ells, (3,), lambda e: e[0] if e else (0, 0, 0)),
        ell_radii=col(ells, (3,), lambda e: e[1] if e else (1, 1, 1)),
        ell_mask=col(ells, (), lambda e: (e[2] if len(e) > 2 else True) if e else False, bool),
        bounds=np.array([[-20, -20, 0], [20, 20, 10]], np.float32),
        starts=np.zeros((1, 3), np.float32),
        goal=np.array([10, 0, 2], np.float32),
    )


def rays_f64(camera):
    """Independent float64 pixel rays (camera frame)."""
    out = np.zeros((camera.height, camera.width, 3))
    th = math.tan(math.radians(camera.fov_h) / 2)
    tv = math.tan(math.radians(camera.fov_v) / 2)
    for r in range(camera.height):
        for c in range(camera.width):
            y = -((c + 0.5) / camera.width * 2 - 1) * th
            z = -((r + 0.5) / camera.height * 2 - 1) * tv
            d = np.array([1.0, y, z])
            out[r, c] = d / np.linalg.norm(d)
    return out


# --------------------------------------------------------------------------------------------
# A small depth-perception setting: two drones, a wall, a 16 x 12 camera (depth perception and
# native-kernel tests)
# --------------------------------------------------------------------------------------------

DEPTH_CAM = Camera(width=16, height=12)
DEPTH_CFG = make_config(perception="depth", camera=DEPTH_CAM, map_shape=(24, 24, 8), grid_cell=0.5,
    grid_shape=(32, 24, 8), t_max=1.0, n_neighbours=1, path_steps=32, segment_samples=16,
)  # fmt: skip
DEPTH_PARAMS = make_params()
DEPTH_BOUNDS = [[-4.0, -6.0, 0.0], [12.0, 6.0, 4.0]]
DEPTH_STARTS = [[0.0, 0.0, 2.0], [-2.0, 1.0, 2.0]]


def depth_world(boxes, starts, goal):
    """A world in DEPTH_BOUNDS with room for two boxes."""
    return world_lib.make_world(
        boxes=boxes, bounds=DEPTH_BOUNDS, starts=starts, goal=goal, capacity=(2, 1, 1)
    )


def wall_box(x=2.5, half_width=2.0):
    """A 0.5 m thick, infinitely tall wall across the corridor at x."""
    return {"center": [x, 0.0, 0.0], "size": [0.5, 2 * half_width, 100.0], "yaw": 0.0}


def far_box():
    """A box far outside the bounds (fills a capacity slot without being seen)."""
    return {"center": [100.0, 100.0, 0.0], "size": [1.0, 1.0, 1.0], "yaw": 0.0}
