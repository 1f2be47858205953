"""A flight as a Rerun recording (rerun-sdk, the ``[viz]`` extra), on one timeline of simulated
seconds (``sim_time``; Rerun's own log_time/log_tick timelines are off).

Entity paths (M drones, instance i = drone i, coloured alike everywhere):

    world/bounds, world/goal, world/obstacles/{boxes,cylinders,ellipsoids}   static
    world/drones     Points3D   positions, one time point per navigation tick, t = (i+1) dt
    world/trails     LineStrips3D  the last TRAIL_S seconds of each drone
    world/v_cmd      Arrows3D   each drone's velocity command (m/s, drawn as m per s)
    world/w1..w4     Points3D   the Percept waypoints, at every perception update (t = k P dt)
    world/path       LineStrips3D  each drone's planned path (descent down its distance field)
    metrics/D, metrics/CS  Scalars per tick
  depth perception only, per drone i, at every perception update:
    world/drone_i/camera        Transform3D (camera pose) + Pinhole (static intrinsics)
    world/drone_i/camera/depth  DepthImage (H x W, metres; invalid pixels 0 = no data)
    world/drone_i/map           Boxes3D: the voxel map's occupied cells
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from goflock_jax import plots

TIMELINE = "sim_time"
TRAIL_S = 2.0  # trail length (s)
TRAIL_STRIDE = 3  # ticks between trail points


def _colours(m: int) -> np.ndarray:
    from matplotlib import colormaps

    return (colormaps["tab10"](np.arange(m) % 10)[:, :3] * 255).astype(np.uint8)


def _log_world(rec, rr, world: dict) -> None:
    (x0, y0, z0), (x1, y1, z1) = world["bounds"]
    rec.log("world/bounds", rr.Boxes3D(mins=[[x0, y0, z0]], sizes=[[x1 - x0, y1 - y0, z1 - z0]],
                                       colors=[[120, 120, 120]]), static=True)  # fmt: skip
    rec.log("world/goal", rr.Points3D([world["goal"]], radii=0.3, colors=[[0, 0, 0]],
                                      labels=["goal"]), static=True)  # fmt: skip
    grey = [[150, 150, 150]]
    boxes = [b for b in world.get("boxes", []) if not plots.is_ground_plane(b)]
    if boxes:
        # tall boxes (walls, pillars) are drawn over the flight volume's height
        centre, half = (
            np.array([b["center"] for b in boxes]),
            np.array([b["size"] for b in boxes]) / 2,
        )
        lo, hi = (
            np.maximum(centre[:, 2] - half[:, 2], z0),
            np.minimum(centre[:, 2] + half[:, 2], z1),
        )
        centre[:, 2], half[:, 2] = (lo + hi) / 2, np.maximum(hi - lo, 0) / 2
        rec.log(
            "world/obstacles/boxes",
            rr.Boxes3D(
                centers=centre,
                half_sizes=half,
                rotation_axis_angles=[
                    rr.RotationAxisAngle(axis=[0, 0, 1], radians=b.get("yaw", 0.0)) for b in boxes
                ],
                colors=grey, fill_mode="solid",
            ),
            static=True,
        )  # fmt: skip
    cylinders = world.get("cylinders", [])
    if cylinders:
        # "infinite" cylinders are drawn over the flight volume's height
        z = np.clip([c["z"] for c in cylinders], z0, z1)
        rec.log(
            "world/obstacles/cylinders",
            rr.Cylinders3D(
                lengths=z[:, 1] - z[:, 0], radii=[c["radius"] for c in cylinders],
                centers=[[*c["center"], zc] for c, zc in zip(cylinders, z.mean(1), strict=True)],
                colors=[[110, 140, 90]], fill_mode="solid",
            ),
            static=True,
        )  # fmt: skip
    ellipsoids = world.get("ellipsoids", [])
    if ellipsoids:
        rec.log(
            "world/obstacles/ellipsoids",
            rr.Ellipsoids3D(centers=[e["center"] for e in ellipsoids],
                            half_sizes=[e["radii"] for e in ellipsoids], colors=grey,
                            fill_mode="solid"),
            static=True,
        )  # fmt: skip


def _trails(states: np.ndarray, n: int) -> list[np.ndarray]:
    """For each tick i >= 1, each drone's strip over the last n ticks (flattened: tick-major)."""
    strips = []
    for i in range(1, len(states)):
        lo = max(0, i - n)
        idx = np.unique(np.r_[np.arange(lo, i + 1, TRAIL_STRIDE), i])
        strips.extend(states[idx].transpose(1, 0, 2))
    return strips


def _blueprint(world: dict, m: int, depth: bool):
    """The default layout: the 3D world from behind the start, D(t)/CS(t), and with depth
    perception the first two drones' depth images."""
    import rerun.blueprint as rrb

    (x0, y0, z0), (x1, y1, z1) = world["bounds"]
    centre, size = np.array([x0 + x1, y0 + y1, z0 + z1]) / 2, np.array([x1 - x0, y1 - y0, z1 - z0])
    eye = rrb.EyeControls3D(  # from behind the start, above: the flock flies away from it
        position=centre + np.array([-0.5, -0.45, 0.35]) * size.max(), look_target=centre,
        eye_up=[0, 0, 1],
    )  # fmt: skip
    views = [rrb.Spatial3DView(origin="world", name="world", eye_controls=eye)]
    if depth:
        views.append(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="metrics", name="D(t), CS(t)"),
                *(
                    rrb.Spatial2DView(origin=f"world/drone_{i}/camera", name=f"drone {i} depth")
                    for i in range(min(m, 2))
                ),
            )  # fmt: skip
        )
    else:
        views.append(rrb.TimeSeriesView(origin="metrics", name="D(t), CS(t)"))
    blueprint = rrb.Blueprint(
        rrb.Horizontal(*views, column_shares=[3, 1]),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE),
    )
    return blueprint


def record(flight, detail, series: dict[str, np.ndarray], path: str | Path) -> None:
    """Write the Rerun recording of ``flight`` (replay.Flight) with its ``detail``
    (replay.Detail) and metric ``series`` (replay.time_series: "D", "CS" per tick) to ``path``
    (.rrd)."""
    import rerun as rr

    path = Path(path)
    if path.suffix != ".rrd":
        raise ValueError(f"--rerun {path}: the recording must end in .rrd")
    cfg = flight.cfg
    dt = cfg.dt
    world = flight.world_dict
    m = flight.pos.shape[1]
    colours = _colours(m)
    labels = [f"drone {i}" for i in range(m)]
    depth = detail.depth is not None
    blueprint = _blueprint(world, m, depth)

    rec = rr.RecordingStream("goflock_replay")
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    rec.save(path, default_blueprint=blueprint)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    _log_world(rec, rr, world)

    # Per navigation tick: state after tick i at (i + 1) dt.
    n = len(flight.pos)
    t_ticks = rr.TimeColumn(TIMELINE, duration=(np.arange(n) + 1) * dt)
    tiled = {"colors": np.tile(colours, (n, 1)), "labels": labels * n}
    rec.send_columns(
        "world/drones", indexes=[t_ticks],
        columns=rr.Points3D.columns(positions=flight.pos.reshape(-1, 3), radii=[0.15] * (n * m),
                                    **tiled).partition([m] * n),
    )  # fmt: skip
    rec.send_columns(
        "world/v_cmd", indexes=[t_ticks],
        columns=rr.Arrows3D.columns(
            origins=flight.pos.reshape(-1, 3), vectors=detail.v_cmd.reshape(-1, 3),
            colors=tiled["colors"],
        ).partition([m] * n),
    )  # fmt: skip
    starts = np.asarray(world["starts"], np.float64)
    strips = _trails(np.concatenate([starts[None], flight.pos]), int(round(TRAIL_S / dt)))
    rec.send_columns(
        "world/trails", indexes=[t_ticks],
        columns=rr.LineStrips3D.columns(strips=strips, colors=tiled["colors"]).partition(
            [m] * n
        ),
    )  # fmt: skip
    for name in ("D", "CS"):
        rec.send_columns(
            f"metrics/{name}", indexes=[t_ticks], columns=rr.Scalars.columns(scalars=series[name])
        )

    # Per perception update k at k P dt (the Percept then holds for the period).
    for k, t in enumerate(detail.period_time):
        rec.set_time(TIMELINE, duration=float(t))
        for j, w in enumerate((detail.w1, detail.w2, detail.w3, detail.w4), start=1):
            rec.log(f"world/w{j}", rr.Points3D(w[k], colors=colours, radii=0.1))
        rec.log("world/path", rr.LineStrips3D(detail.path[k], colors=colours))
        if not depth:
            continue
        for i in range(m):
            cam = f"world/drone_{i}/camera"
            rec.log(cam, rr.Transform3D(translation=detail.camera_pos[k, i],
                                        mat3x3=detail.camera_rot[k, i]))  # fmt: skip
            image = np.where(np.isfinite(detail.depth[k, i]), detail.depth[k, i], 0.0)
            rec.log(f"{cam}/depth", rr.DepthImage(image.astype(np.float32), meter=1.0))
            cells = detail.occupied[k][i]
            rec.log(
                f"world/drone_{i}/map",
                rr.Boxes3D(centers=cells, half_sizes=[[cfg.planner.grid_cell / 2] * 3],
                           colors=[colours[i]], fill_mode="solid"),
            )  # fmt: skip
    if depth:
        cam_cfg = cfg.camera
        fx = 0.5 * cam_cfg.width / cam_cfg.tan_half_h  # the projection of raycast_depth
        fy = 0.5 * cam_cfg.height / cam_cfg.tan_half_v
        for i in range(m):
            rec.log(
                f"world/drone_{i}/camera",
                rr.Pinhole(resolution=[cam_cfg.width, cam_cfg.height], focal_length=[fx, fy],
                           camera_xyz=rr.ViewCoordinates.FLU, image_plane_distance=1.0),
                static=True,
            )  # fmt: skip
    rec.flush()
    rec.disconnect()
