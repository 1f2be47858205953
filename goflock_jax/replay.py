"""Replay: fly one run of a finished study again, with every detail, from its study.json.

A study stores no trajectories: run r of a study is fixed by its study.json (Params, Config,
scenario or world files, seed) and r, since its world is built from SeedSequence([seed, r]) and
its noise key is fold_in(PRNGKey(seed), r) (see `experiment`). `refly` rebuilds the Study and
flies the run again with the study's own compiled chunk runner, so its metrics equal the run's
runs.csv row field for field (tested on the known map and with depth perception).

What the rollout does not record (each drone's w1..w4, planned path, velocity command, depth
image and voxel map) comes from `detail`: a replay-only loop that runs sim's own perception
period (``sim._period``, jitted once) one period at a time and, next to it, the same perception
update, path descent and APF calls on the same inputs, keeping what the period uses internally.
Its positions equal the flight's bit for bit (checked on every replay, tested).

The views are `goflock_jax.video` (MP4/GIF) and `goflock_jax.rerun_log` (a Rerun recording);
their libraries come with the ``[viz]`` extra (`require_viz`).
"""

from __future__ import annotations

import dataclasses
import json
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax import experiment, extras, grid_astar, metrics, parallel, perception, registry, sim
from goflock_jax import world as world_lib
from goflock_jax.params import (
    Config,
    make_config,
    make_params,
    validate_config,
    validate_params,
    with_settings,
)
from goflock_jax.physics import PHYSICS_DEFAULTS, make_physics
from goflock_jax.types import World, replace

VIZ_MODULES = {"video": ("imageio", "imageio_ffmpeg"), "rerun": ("rerun",)}


def require_viz(what: str) -> None:
    """Import the libraries of a view (``"video"`` or ``"rerun"``); a missing one raises
    `extras.MissingExtra` naming the ``[viz]`` extra."""
    for module in VIZ_MODULES[what]:
        extras.require(module, "viz")


# ---------------------------------------------------------------------------------------------
# The study and the flight


def config_from_dict(data: dict) -> Config:
    """The Config that study.json records: grouped (``dataclasses.asdict``, a table per group)
    or flat as older study.json files wrote it (bare names resolve to their group)."""
    try:
        return validate_config(make_config(data))
    except ValueError as err:
        raise ValueError(f"study.json config: {err}") from None


def load_study(folder: str | Path) -> experiment.Study:
    """The Study described by folder/study.json. World files are found as written, else next
    to study.json."""
    folder = Path(folder)
    path = folder / "study.json"
    if not path.exists():
        raise ValueError(f"{folder}: no study.json (is it the --out folder of a goflock run?)")
    data = json.loads(path.read_text())
    for key in ("vary", "randomize"):
        if data.get(key):  # run r has several physical models there; which one is not known here
            raise ValueError(
                f"{path}: the study's {key} = {data[key]}: replay flies one physical model; "
                f"replay a goflock run with --set FIELD=VALUE instead"
            )
    # a study.json written while the physical model was part of Config holds it there
    physics = {k: data["config"].pop(k) for k in PHYSICS_DEFAULTS if k in data["config"]}
    physics.update(data.get("physics", {}))
    files = []
    for f in data["world_files"]:
        candidates = [Path(f), folder / Path(f).name]
        found = next((c for c in candidates if c.exists()), None)
        if found is None:
            raise ValueError(f"{path}: world file {f} not found (nor next to study.json)")
        files.append(str(found))
    return experiment.Study(
        params=validate_params(make_params(**data["params"])),
        cfg=config_from_dict(data["config"]),
        controllers=tuple(data["controllers"]),
        scenario=data["scenario"],
        world_files=tuple(files),
        n_agents=data["n_agents"],
        runs=data["runs"],
        seed=data["seed"],
        physics=make_physics(**physics),
    )


@dataclasses.dataclass
class Flight:
    """One run flown again. Arrays cover the T ticks the episode ran (T dt = row["duration"]).

    pos, vel  f32[T,M,3]  state after each tick (m, m/s)
    w1        f32[T,M,3]  each drone's target waypoint during the tick
    row       the run's metrics, the fields of its runs.csv row (experiment.RUN_FIELDS)
    """

    study: experiment.Study
    controller: str
    run: int
    world: World
    world_name: str
    key: jax.Array
    pos: np.ndarray
    vel: np.ndarray
    w1: np.ndarray
    row: dict

    @property
    def cfg(self) -> Config:
        return with_settings(self.study.cfg, controller=self.controller)

    @property
    def world_dict(self) -> dict:
        return world_lib.world_to_dict(self.world)

    @property
    def title(self) -> str:
        return f"{self.controller} · {self.world_name} · run {self.run}"


def check_run(study: experiment.Study, controller: str, run: int) -> None:
    """ValueError unless ``controller`` is one of the study's and ``run`` one of its runs."""
    if controller not in study.controllers:
        raise ValueError(f"--controller {controller!r}; the study ran {list(study.controllers)}")
    n_total = experiment.ScenarioSource(study).n_total
    if not (isinstance(run, int) and 0 <= run < n_total):
        raise ValueError(f"--run {run} must be an integer in [0, {n_total - 1}]")


def fly(
    study: experiment.Study, controller: str, runs, chunk: int | None = None, n_devices: int = 1
) -> list[Flight]:
    """Fly ``runs`` of ``controller`` again, ``chunk`` scenarios per compiled call over
    ``n_devices`` local devices (with the study's chunk and devices, `goflock run` reuses the
    study's compiled function). Returns one Flight per run."""
    runs = [int(r) for r in runs]
    for r in runs:
        check_run(study, controller, r)
    cfg = with_settings(study.cfg, controller=controller)
    source = experiment.ScenarioSource(study)
    chunk = chunk or len(runs)
    size = parallel.padded_chunk(chunk, n_devices)
    runner = parallel.chunk_runner(cfg, n_devices)
    base = jax.random.PRNGKey(study.seed)
    flights = []
    for start in range(0, len(runs), chunk):
        ids = runs[start : start + chunk]
        worlds, names = zip(*(source.world(r) for r in ids), strict=True)
        for w, name in zip(worlds, names, strict=True):
            world_lib.validate_world(w)
            experiment.check_grid(cfg, w, name)
        padded = list(ids) + [ids[-1]] * (size - len(ids))  # as experiment._prepare_chunk pads
        batch = world_lib.stack_worlds(list(worlds) + [worlds[-1]] * (size - len(ids)))
        keys = experiment.run_keys(base, padded)
        m, traj = runner(study.params, batch, keys, study.physics)
        m = {k: np.asarray(v) for k, v in dataclasses.asdict(m).items()}
        m["planner_converged"] = np.asarray(traj.planner_converged)
        for i, (run, name) in enumerate(zip(ids, names, strict=True)):
            values = {k: v[i] for k, v in m.items()}
            row = experiment._row(cfg, run, name, values, experiment.undefined_metrics(worlds[i]))
            n = int(np.sum(np.asarray(traj.active[i])))  # the ticks the episode ran
            flights.append(
                Flight(
                    study=study,
                    controller=controller,
                    run=run,
                    world=worlds[i],
                    world_name=name,
                    key=keys[i],
                    pos=np.asarray(traj.pos[i, :n]),
                    vel=np.asarray(traj.vel[i, :n]),
                    w1=np.asarray(traj.w1[i, :n]),
                    row=row,
                )
            )
    return flights


def refly(folder: str | Path, run: int, controller: str | None = None) -> Flight:
    """Run ``run`` of ``controller`` (default: the study's first) of the study in ``folder``."""
    study = load_study(folder)
    controller = controller or study.controllers[0]
    check_run(study, controller, run)
    return fly(study, controller, [run])[0]


def metrics_json(flight: Flight) -> str:
    """The replayed run's metrics as JSON, the fields of its runs.csv row (an endless
    time_to_goal is written as Infinity, Python's json reads it back)."""
    return json.dumps(flight.row, indent=2) + "\n"


# ---------------------------------------------------------------------------------------------
# What the rollout does not record


@dataclasses.dataclass
class Detail:
    """Per-tick and per-perception-period data of a Flight (T ticks, K periods, M drones).

    pos, vel     f32[T,M,3]    state after each tick, from the replay loop (= Flight.pos)
    v_cmd        f32[T,M,3]    velocity command of each tick (m/s)
    period_time  f64[K]        time of each perception update (s)
    w1..w4       f32[K,M,3]    each drone's Percept waypoints (perception.Percept)
    goal_visible bool[K,M]
    path         f32[K,M,S,3]  planned path: the descent down the distance field (world m)
    camera_pos   f32[K,M,3]    depth perception: camera position (the believed position)
    camera_rot   f32[K,M,3,3]  camera-to-world rotation (camera x forward, y left, z up)
    depth        f32[K,M,H,W]  depth image (z-depth, m; +inf invalid)
    occupied     K lists of M f32[n,3]: centres of the voxel map's occupied cells
    (the camera fields are None with the known map)
    """

    pos: np.ndarray
    vel: np.ndarray
    v_cmd: np.ndarray
    period_time: np.ndarray
    w1: np.ndarray
    w2: np.ndarray
    w3: np.ndarray
    w4: np.ndarray
    goal_visible: np.ndarray
    path: np.ndarray
    camera_pos: np.ndarray | None = None
    camera_rot: np.ndarray | None = None
    depth: np.ndarray | None = None
    occupied: list | None = None


def _descent(cfg: Config, dist, origin, p, shape):
    """The planned path f32[S,3] (world m) of a drone at believed p, as select_w1 walks it."""
    start = jnp.clip(
        grid_astar.nearest_cell(grid_astar.world_to_cell(p, origin, cfg.planner.grid_cell)),
        0, jnp.asarray(shape, jnp.int32) - 1,
    )  # fmt: skip
    cells = grid_astar.descend_path(dist, start, cfg.planner.path_steps, cfg.kernels)
    return grid_astar.cell_to_world(cells, origin, cfg.planner.grid_cell)


@partial(jax.jit, static_argnames=("cfg",))
def _initial_carry(params, physics, cfg: Config, world: World, key):
    return sim._initial_carry(params, cfg, world, key, physics=physics)


@partial(jax.jit, static_argnames=("cfg",))
def _detail_period(params, physics, cfg: Config, world: World, key, k, carry):
    """sim's period k, plus what it used: (new carry, its records, extras)."""
    new, records = sim._period(
        params, cfg, world, key, k, carry, may_be_done=False, physics=physics
    )
    # The inputs of the period's perception update, derived as sim._period derives them.
    period_key = jax.random.fold_in(key, k)
    k_pose, k_sense = jax.random.split(jax.random.fold_in(period_key, cfg.perception_period))
    believed, pose_error = sim._believed(
        physics, cfg, carry.body.pos, carry.pose_error, sim._pose_key(cfg, k_pose)
    )
    rot = getattr(carry.body, "rot", None)
    pstate, percepts, _ = perception.update_perception(
        params, cfg, world, carry.perception, believed, carry.body.vel, k_sense, rot, physics
    )
    # Each tick's command, from the state before it, as the tick computes it.
    pos_before = jnp.concatenate([carry.body.pos[None], records.pos[:-1]])
    vel_before = jnp.concatenate([carry.body.vel[None], records.vel[:-1]])

    def command(state, tick):
        (radio, pose_error), (t, p, v) = state, tick
        body = replace(carry.body, pos=p, vel=v)
        seen_pos, seen_vel, radio, _, pose_error = sim.flock_view(
            cfg, physics, period_key, k, t, body, radio, pose_error
        )
        return (radio, pose_error), registry.flock_velocities(
            params, cfg.controller, cfg.n_neighbours, seen_pos, seen_vel, percepts, world.goal,
            cfg=cfg, physics=physics,
        )  # fmt: skip

    ticks = jnp.arange(cfg.perception_period)
    _, v_cmd = jax.lax.scan(command, (carry.comm, pose_error), (ticks, pos_before, vel_before))
    extras = {"percept": percepts, "v_cmd": v_cmd}
    if cfg.perception == "depth":
        from goflock_jax import depth_perception
        from goflock_jax import raycast_depth as rd

        m = believed.shape[0]
        keys = jax.random.split(k_sense, m)  # the keys of the update's images

        def image(i):
            rotation = rd.yaw_pitch_rotation(pstate.yaw[i]) if rot is None else rot[i]
            depth = depth_perception.render(
                cfg, world, believed[i], rotation, believed, jnp.arange(m) != i, keys[i],
                level=rot is None, physics=physics,
            )  # fmt: skip
            return depth, rotation

        extras["depth"], extras["camera_rot"] = jax.lax.map(image, jnp.arange(m))
        extras["camera_pos"] = believed
        extras["occupied"] = pstate.log_odds > 0.0
        extras["origin"] = pstate.origin
        extras["path"] = jax.lax.map(
            lambda x: _descent(cfg, x[0], x[1], x[2], cfg.depth.map_shape),
            (pstate.dist, pstate.origin, believed),
        )
    else:
        extras["path"] = jax.lax.map(
            lambda p: _descent(cfg, pstate.dist, pstate.origin, p, cfg.planner.grid_shape), believed
        )
    return new, records, extras


def detail(flight: Flight) -> Detail:
    """Fly ``flight`` again period by period and keep what the rollout does not record.
    Raises RuntimeError if the positions differ from the flight's (they must not)."""
    cfg, study = flight.cfg, flight.study
    n_ticks = len(flight.pos)
    period = cfg.perception_period
    carry = _initial_carry(study.params, study.physics, cfg, flight.world, flight.key)
    recs, extras = [], []
    for k in range(-(-n_ticks // period)):
        carry, rec, ext = _detail_period(
            study.params, study.physics, cfg, flight.world, flight.key, jnp.int32(k), carry
        )
        recs.append(jax.device_get(rec))
        extras.append(jax.device_get(ext))

    def ticks(name):
        return np.concatenate([getattr(r, name) for r in recs])[:n_ticks]

    def periods(get):
        return np.stack([get(e) for e in extras])

    pos = ticks("pos")
    if not np.array_equal(pos, flight.pos):
        worst = float(np.max(np.abs(pos - flight.pos)))
        raise RuntimeError(f"replay loop left the flight's path (by up to {worst:.3g} m)")
    out = Detail(
        pos=pos,
        vel=ticks("vel"),
        v_cmd=np.concatenate([e["v_cmd"] for e in extras])[:n_ticks],
        period_time=np.arange(len(extras)) * period * cfg.dt,
        w1=periods(lambda e: e["percept"].w1),
        w2=periods(lambda e: e["percept"].w2),
        w3=periods(lambda e: e["percept"].w3),
        w4=periods(lambda e: e["percept"].w4),
        goal_visible=periods(lambda e: e["percept"].goal_visible),
        path=periods(lambda e: e["path"]),
    )
    if cfg.perception == "depth":
        out.camera_pos = periods(lambda e: e["camera_pos"])
        out.camera_rot = periods(lambda e: e["camera_rot"])
        out.depth = periods(lambda e: e["depth"])
        cell = cfg.planner.grid_cell
        out.occupied = [
            [o + (np.argwhere(occ) + 0.5) * cell for o, occ in zip(*cells, strict=True)]
            for cells in ((e["origin"], e["occupied"]) for e in extras)
        ]
    return out


def time_series(flight: Flight) -> dict[str, np.ndarray]:
    """D(t), CS(t) (NaN where undefined) at the end of each tick: t (s), D (m), CS."""
    d = np.asarray(metrics.dispersion(flight.pos))
    cs, ok = (np.asarray(a) for a in metrics.cosine_similarity(flight.vel))
    t = (np.arange(len(flight.pos)) + 1) * flight.cfg.dt
    return {"t": t, "D": d, "CS": np.where(ok, cs, np.nan)}


def write_video(flight: Flight, path: str | Path, fps: float = 15.0) -> int:
    """The flight's video (goflock_jax.video) at ``path`` (.mp4/.gif); returns its frames."""
    from goflock_jax import video

    video.check_fps(fps)
    require_viz("video")
    frames = video.frames(
        flight.world_dict, flight.pos, flight.vel, flight.w1, flight.cfg.dt, fps, flight.title
    )
    return video.write(path, frames, fps)


def write_recording(flight: Flight, path: str | Path) -> Detail:
    """The flight's Rerun recording (goflock_jax.rerun_log) at ``path`` (.rrd); returns the
    Detail it was made from."""
    from goflock_jax import rerun_log

    if Path(path).suffix != ".rrd":
        raise ValueError(f"--rerun {path}: the recording must end in .rrd")
    require_viz("rerun")
    det = detail(flight)
    rerun_log.record(flight, det, time_series(flight), path)
    return det


def write_study_videos(
    study: experiment.Study, folder: str | Path, k: int, fps: float = 15.0
) -> list[Path]:
    """Videos of the first ``k`` runs of each controller, as ``folder``/video-NAME-run-R.mp4;
    flown with the study's chunk and devices, so its compiled chunk runner is reused."""
    n_devices = len(parallel.local_devices(study.devices))
    n = min(k, experiment.ScenarioSource(study).n_total)
    paths = []
    for controller in study.controllers:
        for f in fly(study, controller, range(n), study.chunk, n_devices):
            path = Path(folder) / f"video-{controller}-run-{f.run}.mp4"
            write_video(f, path, fps)
            paths.append(path)
    return paths
