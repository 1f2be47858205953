"""A flight as a video: top view and side view (x-z) side by side, with obstacles, the drones
and their short trails, each drone's w1, the goal, and the time, D(t) and CS(t) overlaid.

Frames are drawn with Matplotlib (Agg): the obstacles once, then per frame only the moving
artists over the saved background (blitting), ~10 ms a frame. Frame j shows the state at
t = j / fps (real time), so a flight of T seconds gives floor(T fps) + 1 frames. MP4 (H.264)
is written by imageio with the ffmpeg binary that the imageio-ffmpeg wheel brings, GIF by
Pillow; both come with the ``[viz]`` extra.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from goflock_jax import metrics, plots  # noqa: E402

SIZE = (1280, 544)  # pixels (width, height); multiples of 16 for H.264
TRAIL_S = 2.0  # trail length (s)
FORMATS = (".mp4", ".gif")


def frame_times(duration: float, fps: float) -> np.ndarray:
    """Times (s) of the frames of a flight lasting ``duration`` s: 0, 1/fps, ... <= duration."""
    return np.arange(int(np.floor(duration * fps + 1e-9)) + 1) / fps


def frames(
    world: dict, pos, vel, w1, dt: float, fps: float = 15.0, title: str = ""
) -> Iterator[np.ndarray]:
    """Frames uint8[H,W,3] (H, W = SIZE) of a flight.

    world: the world's JSON dict (world.world_to_dict); pos, vel, w1 f32[T,M,3]: the state
    after each of the T ticks of dt seconds and each drone's w1 during it (sim.Trajectory,
    active ticks only); fps: frames per simulated second.
    """
    pos, vel, w1 = (np.asarray(a, np.float64) for a in (pos, vel, w1))
    starts = np.asarray(world["starts"], np.float64)
    states = np.concatenate([starts[None], pos])  # state i at time i * dt
    vels = np.concatenate([np.zeros_like(starts)[None], vel])
    targets = np.concatenate([w1[:1], w1]) if len(w1) else np.asarray(starts)[None]
    d_t = np.asarray(metrics.dispersion(states))
    cs_t, cs_ok = (np.asarray(a) for a in metrics.cosine_similarity(vels))
    m = starts.shape[0]
    colours = plt.get_cmap("tab10")(np.arange(m) % 10)
    goal = np.asarray(world["goal"])

    fig = plt.figure(figsize=(SIZE[0] / 100, SIZE[1] / 100), dpi=100)
    top = fig.add_axes((0.05, 0.1, 0.43, 0.78))
    side = fig.add_axes((0.55, 0.1, 0.43, 0.78))
    plots.draw_world_top(top, world)
    plots.draw_world_side(side, world)
    top.set(xlabel="x (m)", ylabel="y (m)", title="top view")
    side.set(xlabel="x (m)", ylabel="altitude z (m)", title="side view")
    for ax, (a, b) in ((top, (0, 1)), (side, (0, 2))):
        ax.plot(goal[a], goal[b], "k*", ms=14, zorder=3)
    fig.text(0.05, 0.955, title, ha="left", va="center", fontsize=12)
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)

    def artists(ax):
        trails = [ax.plot([], [], lw=1.2, color=c, animated=True)[0] for c in colours]
        drones = ax.scatter(np.zeros(m), np.zeros(m), s=30, c=colours, zorder=4, animated=True)
        w1s = ax.scatter(np.zeros(m), np.zeros(m), s=40, c=colours, marker="x", animated=True)
        return trails, drones, w1s

    views = [(top, (0, 1), *artists(top)), (side, (0, 2), *artists(side))]
    overlay = fig.text(0.98, 0.955, "", ha="right", va="center", family="monospace",
                       fontsize=12, animated=True)  # fmt: skip
    trail_n = max(1, int(round(TRAIL_S / dt)))
    last = len(states) - 1
    try:
        for t in frame_times(last * dt, fps):
            i = min(int(round(t / dt)), last)
            fig.canvas.restore_region(background)
            for ax, (a, b), trails, drones, w1s in views:
                lo = max(0, i - trail_n)
                for k, line in enumerate(trails):
                    line.set_data(states[lo : i + 1, k, a], states[lo : i + 1, k, b])
                    ax.draw_artist(line)
                drones.set_offsets(states[i][:, [a, b]])
                w1s.set_offsets(targets[i][:, [a, b]])
                ax.draw_artist(w1s)
                ax.draw_artist(drones)
            cs = f"{cs_t[i]:5.2f}" if cs_ok[i] else "  n/a"
            overlay.set_text(f"t = {i * dt:5.1f} s   D(t) = {d_t[i]:5.2f} m   CS(t) = {cs}")
            fig.draw_artist(overlay)
            fig.canvas.blit(fig.bbox)
            yield np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    finally:
        plt.close(fig)


def write(path: str | Path, frame_iter, fps: float = 15.0) -> int:
    """Write frames to ``path`` (.mp4: H.264; .gif); returns the number of frames."""
    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise ValueError(f"--video {path}: the file must end in one of {list(FORMATS)}")
    if path.suffix.lower() == ".mp4":
        options = dict(codec="libx264", quality=7, macro_block_size=16, ffmpeg_log_level="error")
        writer = imageio.get_writer(path, fps=fps, **options)
    else:
        writer = imageio.get_writer(path, mode="I", duration=1000.0 / fps, loop=0)
    n = 0
    with warnings.catch_warnings(), writer:
        # imageio-ffmpeg starts its encoder with subprocess (fork and exec at once: safe)
        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
        for frame in frame_iter:
            writer.append_data(frame)
            n += 1
    return n


def check_fps(fps: float) -> None:
    if not (np.isfinite(fps) and 0 < fps <= 120):
        raise ValueError(f"--fps {fps} must be a number in (0, 120]")
