"""Figures in the style of the paper: top view of trajectories among obstacles, a side view
(altitude over distance travelled), and the dispersion D(t) and cosine similarity CS(t) below,
one column per controller."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patches  # noqa: E402

from goflock_jax import metrics  # noqa: E402


def draw_world_top(ax, world: dict) -> None:
    """Obstacles seen from above (world as the JSON dict of world.save_world)."""
    style = dict(facecolor="0.75", edgecolor="0.35", linewidth=0.6)
    for b in world.get("boxes", []):
        (cx, cy, _), (sx, sy, _), yaw = b["center"], b["size"], b.get("yaw", 0.0)
        c, s = np.cos(yaw), np.sin(yaw)
        corner = np.array([cx, cy]) - np.array([[c, -s], [s, c]]) @ np.array([sx / 2, sy / 2])
        if is_ground_plane(b):
            continue
        ax.add_patch(patches.Rectangle(corner, sx, sy, angle=np.degrees(yaw), **style))
    for cyl in world.get("cylinders", []):
        ax.add_patch(patches.Circle(cyl["center"], cyl["radius"], **style))
    for e in world.get("ellipsoids", []):
        (cx, cy, _), (a, b, _) = e["center"], e["radii"]
        ax.add_patch(patches.Ellipse((cx, cy), 2 * a, 2 * b, alpha=0.5, **style))
    (x0, y0, _), (x1, y1, _) = world["bounds"]
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")


def is_ground_plane(box: dict) -> bool:
    """The forest's ground plane: a box wider than 100 m both ways (not drawn)."""
    return box["size"][0] > 100 and box["size"][1] > 100


def draw_world_side(ax, world: dict) -> None:
    """Obstacles projected along y onto the x-z plane (translucent: they may overlap)."""
    style = dict(facecolor="0.6", edgecolor="none", alpha=0.25)
    (x0, _, z0), (x1, _, z1) = world["bounds"]
    for b in world.get("boxes", []):
        if is_ground_plane(b):
            continue
        (cx, _, cz), (sx, sy, sz), yaw = b["center"], b["size"], b.get("yaw", 0.0)
        half_x = 0.5 * (abs(sx * np.cos(yaw)) + abs(sy * np.sin(yaw)))
        ax.add_patch(patches.Rectangle((cx - half_x, cz - sz / 2), 2 * half_x, sz, **style))
    for cyl in world.get("cylinders", []):
        (cx, _), r, (za, zb) = cyl["center"], cyl["radius"], cyl["z"]
        za, zb = max(za, z0 - 1.0), min(zb, z1 + 1.0)  # "infinite" cylinders
        ax.add_patch(patches.Rectangle((cx - r, za), 2 * r, zb - za, **style))
    for e in world.get("ellipsoids", []):
        (cx, _, cz), (a, _, c) = e["center"], e["radii"]
        ax.add_patch(patches.Ellipse((cx, cz), 2 * a, 2 * c, **style))
    ax.set_xlim(x0, x1)
    ax.set_ylim(z0, z1)


def study_figure(study, figure_runs: dict, path: str | Path) -> None:
    """One column per controller: trajectories of its first run from above and from the side
    (altitude over the distance each drone has travelled), then D(t) and CS(t)."""
    controllers = [c for c in study.controllers if (c, 0) in figure_runs]
    n = max(len(controllers), 1)
    fig, axes = plt.subplots(
        4, n, figsize=(5.5 * n, 11), squeeze=False, gridspec_kw={"height_ratios": [2.2, 1, 1, 1]}
    )
    for col, controller in enumerate(controllers):
        run = figure_runs[(controller, 0)]
        active = np.asarray(run["active"], bool)
        pos, vel = np.asarray(run["pos"])[active], np.asarray(run["vel"])[active]
        world = run["world"]
        ax = axes[0, col]
        draw_world_top(ax, world)
        starts = np.asarray(world["starts"])
        for i in range(pos.shape[1]):
            path_i = np.concatenate([starts[i : i + 1], pos[:, i]], axis=0)
            ax.plot(path_i[:, 0], path_i[:, 1], lw=1.0)
        if len(pos):
            ax.plot(pos[-1, :, 0], pos[-1, :, 1], "r.", ms=6)
        goal = world["goal"]
        ax.plot(goal[0], goal[1], "k*", ms=12)
        ax.set_title(f"{controller}: {study.scenario or 'world file'}, run 0")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        side = axes[1, col]
        for i in range(pos.shape[1]):
            path_i = np.concatenate([starts[i : i + 1], pos[:, i]], axis=0)
            travelled = np.concatenate(
                [[0.0], np.cumsum(np.linalg.norm(np.diff(path_i, axis=0), axis=1))]
            )
            side.plot(travelled, path_i[:, 2], lw=1.0)
        (_, _, z0), (_, _, z1) = world["bounds"]
        side.set_ylim(z0, z1)
        side.set_xlabel("distance travelled (m)")
        side.set_ylabel("altitude z (m)")

        dt = study.cfg.dt
        t = (np.arange(len(pos)) + 1) * dt
        d = np.asarray(metrics.dispersion(pos)) if len(pos) else np.zeros(0)
        cs, ok = (np.asarray(a) for a in metrics.cosine_similarity(vel)) if len(vel) else (
            np.zeros(0), np.zeros(0, bool))  # fmt: skip
        axes[2, col].plot(t, d)
        axes[2, col].set_ylabel("D(t) (m)")
        axes[3, col].plot(t, np.where(ok, cs, np.nan))
        axes[3, col].set_ylabel("CS(t)")
        axes[3, col].set_ylim(-0.1, 1.05)
        axes[3, col].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
