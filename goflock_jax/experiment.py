"""Monte-Carlo studies: scenario batches run in fixed-size chunks, written incrementally.

A study is (scenario source × controllers × runs). Each chunk of ``chunk`` runs is one call of
the compiled `batch_rollout` (one compile per controller serves every chunk: the last chunk is
padded with copies of its last scenario, whose results are dropped). After every chunk its rows
are appended to ``runs.csv``; ``--resume`` reads them back and runs only what is missing, so an
interrupted study loses at most one chunk. ``summary.json`` and the figure are rewritten from
``runs.csv`` at the end.

Run r of a generated scenario uses world seed SeedSequence([seed, r]) and noise key
fold_in(PRNGKey(seed), r): the same (seed, r) gives the same run whatever the chunking.

A study may vary Physics fields in the same compiled program (`variation`): ``vary`` flies
every run at each point of a grid of values (rows keyed by controller, point and run, a column
per varied field; summary.json keyed "<controller>@<FIELD>=<value>"), ``randomize`` gives each
run its own value of a field (drawn from the study seed and the run, recorded in its column).
Run r at a point is the run r of a study with those values set: the same world and noise key.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from goflock_jax import metrics, native, parallel, scenarios
from goflock_jax import world as world_lib
from goflock_jax.checks import check_delta, check_grid, check_physics
from goflock_jax.params import (
    Config,
    make_config,
    params_to_dict,
    validate_config,
    validate_params,
    with_settings,
)
from goflock_jax.physics import PHYSICS_DEFAULTS, Physics, default_physics, physics_to_dict
from goflock_jax.types import Params, World
from goflock_jax.variation import (
    check_variation,
    draw,
    grid,
    point_label,
    summary_key,
    value_text,
)

# collision_response says how the collision flags were counted: under "stop" the run ended at
# its first collision; under "pass" and "contact" it went on, and a flag marks any collision
# over the whole flight (under "contact" every touch of an obstacle is one: the drone's centre
# is then drone_radius < collision_radius from it, and min_obstacle is never below drone_radius).
RUN_FIELDS = [
    "controller", "run", "world", "collision_response", "success", "collision",
    "obstacle_collision",
    "interagent_collision", "arrived", "D", "CS", "AV", "min_interagent", "min_obstacle",
    "time_to_goal", "duration", "planner_converged",
]  # fmt: skip
FIGURE_RUNS = 1  # trajectories kept per controller for the figure


@dataclasses.dataclass
class Study:
    """What to run. Exactly one of ``scenario`` / ``world_files`` is set.

    scenario     a generator name in scenarios.SCENARIOS
    world_files  user worlds (JSON); each is run ``runs`` times with different noise keys
    controllers  controller names (each runs the same scenarios)
    n_agents     drones per scenario (generated scenarios only; files fix their own)
    runs         runs per scenario source (per file for world_files)
    seed         study seed
    chunk        scenarios per compiled call (rounded up to a multiple of the device count)
    devices      local devices to shard each chunk over (None: all)
    physics      the physical and sensor model, scalar leaves (None: the defaults); traced,
                 so another value flies in the same compiled program
    vary         {Physics field: values}: every run flies at each point of the grid of these
                 values (the first field slowest), in the same compiled program
    randomize    {Physics field: (lo, hi)}: run r flies with its own value of the field,
                 uniform on [lo, hi] (`variation.draw`)
    """

    params: Params
    cfg: Config
    controllers: tuple[str, ...] = ("goflock",)
    scenario: str | None = "pillars"
    world_files: tuple[str, ...] = ()
    n_agents: int | None = None
    runs: int = 8
    seed: int = 0
    chunk: int = 8
    devices: int | None = None
    physics: Physics | None = None
    vary: dict = dataclasses.field(default_factory=dict)
    randomize: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.physics is None:
            self.physics = default_physics()

    def describe(self) -> dict:
        varied = self.vary.keys() | self.randomize.keys()
        physics = {k: v for k, v in physics_to_dict(self.physics).items() if k not in varied}
        out = {
            "scenario": self.scenario,
            "world_files": list(self.world_files),
            "controllers": list(self.controllers),
            "n_agents": self.n_agents,
            "runs": self.runs,
            "seed": self.seed,
            "params": params_to_dict(self.params),
            "physics": physics,
            "config": dataclasses.asdict(self.cfg),
        }
        if self.vary:  # written only when used: a plain study's study.json is as before
            out["vary"] = {k: [float(value_text(v)) for v in vs] for k, vs in self.vary.items()}
        if self.randomize:
            out["randomize"] = {
                k: [float(value_text(v)) for v in b] for k, b in self.randomize.items()
            }
        return out

    @property
    def fields(self) -> list[str]:
        """runs.csv's columns: RUN_FIELDS, then one per varied and randomised field."""
        return RUN_FIELDS + list(self.vary) + list(self.randomize)

    @property
    def points(self) -> list[dict]:
        """The grid points of ``vary`` ([{}] when nothing varies)."""
        return grid(self.vary)


_fold_in_each = jax.jit(jax.vmap(jax.random.fold_in, in_axes=(None, 0)))


def run_keys(base: jax.Array, runs) -> jax.Array:
    """The noise keys of runs ``runs`` (ints): ``fold_in(base, run)`` each, in one compiled call
    (one compile per count)."""
    return _fold_in_each(base, np.asarray(runs, np.uint32))


def world_seed(seed: int, run: int) -> int:
    return int(np.random.SeedSequence([seed, run]).generate_state(1)[0])


class ScenarioSource:
    """Builds the World of run r, for a generator or a list of files."""

    def __init__(self, study: Study):
        self.study = study
        if study.world_files:
            worlds = [world_lib.load_world(f) for f in study.world_files]
            for f, w in zip(study.world_files, worlds, strict=True):
                world_lib.validate_world(w)
                if w.n_agents != worlds[0].n_agents:
                    raise ValueError(
                        f"--world {f}: {w.n_agents} starts, but {study.world_files[0]} has "
                        f"{worlds[0].n_agents}; every world of one study needs the same count"
                    )
            self.file_worlds = world_lib.unstack_worlds(world_lib.stack_worlds(worlds))
            self.n_total = len(worlds) * study.runs
        else:
            if study.scenario not in scenarios.SCENARIOS:
                raise ValueError(
                    f"--scenario {study.scenario!r}; allowed: {sorted(scenarios.SCENARIOS)}"
                )
            self.n_total = study.runs

    def world(self, run: int) -> tuple[World, str]:
        study = self.study
        if study.world_files:
            i = run // study.runs
            return self.file_worlds[i], Path(study.world_files[i]).name
        s = world_seed(study.seed, run)
        kwargs = {} if study.n_agents is None else {"n_agents": study.n_agents}
        kwargs["formation"] = study.cfg.readings.start_formation
        if study.scenario == "forest":  # the paper's two layouts, alternating by run
            kwargs["layout"] = run % 2
        if study.scenario == "pillars":
            kwargs["layout"] = study.cfg.readings.pillars_layout
        world = scenarios.SCENARIOS[study.scenario](s, **kwargs)
        return world, f"{study.scenario}:{s}"


def undefined_metrics(world: World) -> set[str]:
    """Metrics a world cannot have: min_interagent with one drone, min_obstacle without
    obstacles (written as empty cells, summarised as n/a; never a placeholder number)."""
    out = set()
    if np.shape(world.starts)[0] < 2:
        out.add("min_interagent")
    if not any(np.any(np.asarray(m)) for m in (world.box_mask, world.cyl_mask, world.ell_mask)):
        out.add("min_obstacle")
    return out


def _row(cfg: Config, run: int, name: str, m: dict, undefined=frozenset(), varied=None) -> dict:
    row = {"controller": cfg.controller, "run": run, "world": name,
           "collision_response": cfg.collision_response}  # fmt: skip
    for key in RUN_FIELDS[4:]:
        value = m[key]
        row[key] = bool(value) if value.dtype == bool else float(value)
    for key in undefined:
        row[key] = ""
    row.update({k: value_text(v) for k, v in (varied or {}).items()})
    return row


def read_runs(path: Path) -> dict[str, np.ndarray]:
    """runs.csv as columns (controller/world/collision_response as str, flags as bool, metrics
    as float)."""
    if not path.exists() or path.stat().st_size == 0:
        return {}
    with path.open() as f:
        reader = csv.reader(f)
        header = next(reader, None)
        rows = [r for r in reader if len(r) == len(header)]  # a torn last line is dropped
    cols = {name: np.array([r[i] for r in rows]) for i, name in enumerate(header)}
    for name in RUN_FIELDS[4:]:
        text = cols[name]
        is_flag = len(text) and text[0] in ("True", "False")
        # an empty cell: a metric the run cannot have (undefined_metrics)
        cols[name] = text == "True" if is_flag else np.where(text == "", "nan", text).astype(float)
    for name in header[len(RUN_FIELDS) :]:  # varied / randomised Physics fields
        cols[name] = cols[name].astype(float)
    cols["run"] = cols["run"].astype(np.int64)
    return cols


def point_labels(cols: dict, vary) -> np.ndarray:
    """Each row's grid point (`variation.point_label`) from its varied-field columns."""
    n = len(cols.get("run", []))
    return np.array(
        [point_label({k: cols[k][i] for k in vary}) for i in range(n)], dtype=object
    ).astype(str)


def _select(cols: dict, mask: np.ndarray) -> dict:
    return {k: v[mask] for k, v in cols.items()}


def part_dir(out: Path, process: int, n_processes: int) -> Path:
    """Where a process writes its runs: the study folder itself, or part-I/ of it when the
    study is split over several processes."""
    return out if n_processes == 1 else out / f"part-{process}"


def run_study(study: Study, out_dir: str | Path, resume: bool = False, progress=True) -> dict:
    """Run a study into out_dir (runs.csv, summary.json, figure.png); returns the summary.

    Over several processes (jax.distributed), process I runs the runs r with r % P == I into
    out_dir/part-I/ and process 0 merges the parts into out_dir/runs.csv, ordered as a
    single-process run would write it.
    """
    validate_params(study.params)
    validate_config(study.cfg)
    check_physics(study.physics, study.cfg)
    check_delta(study.params, study.cfg)
    vary, randomize = check_variation(study.vary, study.randomize)
    study = dataclasses.replace(study, vary=vary, randomize=randomize)
    check_varied_physics(study)
    for c in study.controllers:
        validate_config(with_settings(study.cfg, controller=c))
    if study.runs < 1 or study.chunk < 1:
        raise ValueError(f"runs = {study.runs} and chunk = {study.chunk} must be integers >= 1")
    # Decided once for the whole study (and recorded in study.json's config): every chunk and
    # controller traces with the same kernels.
    kernels = native.resolve(study.cfg.kernels)
    study = dataclasses.replace(study, cfg=with_settings(study.cfg, kernels=kernels))
    n_devices = len(parallel.local_devices(study.devices))
    source = ScenarioSource(study)
    first, first_name = source.world(0)
    validate_config(study.cfg, n_agents=first.n_agents)
    check_grid(study.cfg, first, first_name)

    process, n_processes = jax.process_index(), jax.process_count()
    out = Path(out_dir)
    mine = part_dir(out, process, n_processes)
    check_writable(mine)
    runs_csv, study_json = mine / "runs.csv", out / "study.json"
    description = study.describe()
    if resume and study_json.exists():
        # Run r is the same whatever the total, so a resumed study may ask for more runs.
        previous = json.loads(study_json.read_text())
        if resume_key(previous) != resume_key(json.loads(json.dumps(description))):
            raise ValueError(f"--resume: {study_json} describes a different study; use a new --out")
    elif runs_csv.exists() and not resume:
        runs_csv.unlink()
    if process == 0:
        write_atomic(study_json, json.dumps(description, indent=2) + "\n")
    if resume:
        repair_runs(runs_csv, study.fields)
    existing = read_runs(runs_csv) if resume else {}
    done = set(
        zip(
            existing.get("controller", []), point_labels(existing, study.vary),
            existing.get("run", []), strict=True,
        )
    )  # fmt: skip
    figure_runs = _load_figure_runs(mine) if resume else {}
    my_runs = [r for r in range(source.n_total) if r % n_processes == process]
    points = study.points

    total = len(my_runs) * len(study.controllers) * len(points)
    bar = tqdm(total=total, initial=len(done), desc="flights", unit="run", disable=not progress)
    timing = {}
    new_file = not runs_csv.exists() or runs_csv.stat().st_size == 0
    with runs_csv.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=study.fields)
        if new_file:
            writer.writeheader()
        for controller in study.controllers:
            cfg = with_settings(study.cfg, controller=controller)
            todo = [
                (p, r) for p in points for r in my_runs
                if (controller, point_label(p), r) not in done
            ]  # fmt: skip
            chunks = [todo[s : s + study.chunk] for s in range(0, len(todo), study.chunk)]
            ready = _prepare_chunk(study, source, chunks[0], n_devices) if chunks else None
            for i, ids in enumerate(chunks):
                t0 = time.perf_counter()
                flying = _launch_chunk(study, cfg, ready, n_devices)
                # the next chunk's worlds are built while this one flies (dispatch is async)
                if i + 1 < len(chunks):
                    ready = _prepare_chunk(study, source, chunks[i + 1], n_devices)
                new_rows, trajs = _chunk_rows(study, cfg, *flying)
                timing.setdefault(controller, []).append(time.perf_counter() - t0)
                for run, traj in trajs.items():
                    figure_runs[(controller, run)] = traj
                if trajs:  # before the rows: a run in runs.csv has its figure data saved
                    _save_figure_runs(mine, figure_runs)
                writer.writerows(new_rows)
                f.flush()
                bar.update(len(ids))
    bar.close()
    if n_processes > 1:
        parallel.barrier("goflock-study-parts-written")
        if process != 0:
            return {}
        merged = _merge_parts(out, n_processes, study)
        _write_csv(out / "runs.csv", merged, study.fields)
        figure_runs = _load_figure_runs(part_dir(out, 0, n_processes))
    summary = write_outputs(study, out, read_runs(out / "runs.csv"), figure_runs)
    if timing:
        summary["timing_s"] = {
            c: {"first_chunk": t[0], "total": float(np.sum(t)), "chunks": len(t)}
            for c, t in timing.items()
        }
        summary["devices"] = n_devices
        write_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def resume_key(description: dict) -> dict:
    """What a resumed study must share with the first: everything but the number of runs
    (run r is the same whatever the total) and the kernels (native and xla give the same
    numbers bit for bit)."""
    same = {k: v for k, v in description.items() if k != "runs"}
    same.setdefault("vary", {})
    same.setdefault("randomize", {})
    config = dict(same.get("config", {}))
    # an older study.json held the physical model in its config, and wrote the config flat:
    # compare both as written today
    physics = {k: config.pop(k) for k in PHYSICS_DEFAULTS if k in config}
    # a field added since then is missing there: it flew the default (which is the old model)
    defaults = physics_to_dict(default_physics())
    same["physics"] = {**defaults, **physics, **same.get("physics", {})}
    try:
        config = json.loads(json.dumps(dataclasses.asdict(make_config(config))))
    except ValueError:  # not a config of this version: a different study
        pass
    same["config"] = {k: v for k, v in config.items() if k != "kernels"}
    return same


def check_writable(folder: Path) -> None:
    """Create ``folder`` and write a probe file in it, or raise a ValueError naming it (before
    any flight)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ValueError(f"--out {folder}: cannot write there ({err.strerror or err})") from None


def check_varied_physics(study: Study) -> None:
    """The rules across Physics and Config (`validate_physics`) at every grid point and at
    both bounds of every randomised field, before anything compiles."""
    cases = [
        {**point, **{k: b[i] for k, b in study.randomize.items()}}
        for point in study.points
        for i in (0, 1)
    ]
    for case in cases:
        physics = dataclasses.replace(study.physics, **{k: jnp.float32(v) for k, v in case.items()})
        try:
            check_physics(physics, study.cfg)
        except ValueError as err:
            raise ValueError(f"vary/randomize at {point_label(case)}: {err}") from None


def repair_runs(path: Path, fields=tuple(RUN_FIELDS)) -> None:
    """Cut a last line that was not completely written (the process was killed mid-write):
    every complete row ends in a newline. A header cut short leaves an empty file."""
    if not path.exists():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        write_atomic(path, data[: data.rfind(b"\n") + 1])
    header = path.read_text().split("\n", 1)[0].strip()
    if header and header.split(",") != list(fields):
        raise ValueError(f"--resume: {path} has the header {header!r}, not {list(fields)}")


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write a file whole or not at all (a temporary file renamed over it)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)


def _write_csv(path: Path, cols: dict, fields=tuple(RUN_FIELDS)) -> None:
    n = len(cols.get("run", []))
    buf = io.StringIO(newline="")
    writer = csv.writer(buf)
    writer.writerow(fields)
    for i in range(n):
        writer.writerow(
            [_csv_text(cols[k][i]) if k in RUN_FIELDS else value_text(cols[k][i]) for k in fields]
        )
    write_atomic(path, buf.getvalue())


def _csv_text(value) -> str:
    if isinstance(value, bool | np.bool_):
        return str(bool(value))
    if isinstance(value, float | np.floating) and np.isnan(value):
        return ""  # an undefined metric, as first written
    if isinstance(value, float | np.floating):
        return repr(float(value))
    return str(value)


def _merge_parts(out: Path, n_processes: int, study: Study) -> dict:
    """Every process's rows in single-process order: by controller, grid point, then run."""
    parts = [read_runs(part_dir(out, p, n_processes) / "runs.csv") for p in range(n_processes)]
    parts = [p for p in parts if p]
    cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    rank = {c: i for i, c in enumerate(study.controllers)}
    point_rank = {point_label(p): i for i, p in enumerate(study.points)}
    points = [point_rank[label] for label in point_labels(cols, study.vary)]
    order = np.lexsort((cols["run"], points, [rank[c] for c in cols["controller"]]))
    return {k: v[order] for k, v in cols.items()}


def chunk_physics(study: Study, items: list[tuple[dict, int]]) -> Physics:
    """The Physics of a chunk of (grid point, run) items: the varied and randomised fields
    f32[len(items)] (one value per scenario), every other field the study's scalar."""
    columns = {name: [p[name] for p, _ in items] for name in study.vary}
    for name, (lo, hi) in study.randomize.items():
        columns[name] = [draw(study.seed, r, name, lo, hi) for _, r in items]
    batched = {k: jnp.asarray(np.asarray(v, np.float32)) for k, v in columns.items()}
    return dataclasses.replace(study.physics, **batched)


def _prepare_chunk(study: Study, source: ScenarioSource, items, n_devices) -> dict:
    """The host side of a chunk of (grid point, run) items: its worlds (validated), the padded
    batch, the noise keys and the physics rows."""
    ids = [r for _, r in items]
    worlds, names = zip(*(source.world(r) for r in ids), strict=True)
    for w, name in zip(worlds, names, strict=True):
        world_lib.validate_world(w)
        check_grid(study.cfg, w, name)
    # Padding (copies of the last scenario, results dropped) keeps one compiled shape.
    size = parallel.padded_chunk(study.chunk, n_devices)
    batch = world_lib.stack_worlds(list(worlds) + [worlds[-1]] * (size - len(worlds)))
    runs = list(ids) + [ids[-1]] * (size - len(ids))
    keys = run_keys(jax.random.PRNGKey(study.seed), runs)
    physics = study.physics
    if study.vary or study.randomize:
        physics = chunk_physics(study, list(items) + [items[-1]] * (size - len(items)))
    return dict(items=items, ids=ids, worlds=worlds, names=names, batch=batch, keys=keys,
                physics=physics)  # fmt: skip


def _launch_chunk(study: Study, cfg: Config, chunk: dict, n_devices):
    """Start flying a prepared chunk: (chunk, metrics, trajectories), not yet computed."""
    m, traj = parallel.chunk_runner(cfg, n_devices)(
        study.params, chunk["batch"], chunk["keys"], chunk["physics"]
    )
    return chunk, m, traj


def _chunk_rows(study: Study, cfg: Config, chunk: dict, m, traj):
    """A flown chunk's rows and the figure's trajectories (waits for the flights)."""
    items, ids, worlds, physics = chunk["items"], chunk["ids"], chunk["worlds"], chunk["physics"]
    m = {k: np.asarray(v) for k, v in dataclasses.asdict(m).items()}
    m["planner_converged"] = np.asarray(traj.planner_converged)
    rows, trajs = [], {}
    first_point = study.points[0]
    for i, (run, name) in enumerate(zip(ids, chunk["names"], strict=True)):
        values = {k: v[i] for k, v in m.items()}
        varied = {**items[i][0]}
        varied.update({k: float(getattr(physics, k)[i]) for k in study.randomize})
        rows.append(_row(cfg, run, name, values, undefined_metrics(worlds[i]), varied))
        # only these trajectories leave the device (the figure shows the first grid point)
        if run < FIGURE_RUNS and items[i][0] == first_point:
            trajs[run] = {
                "pos": np.asarray(traj.pos[i]), "vel": np.asarray(traj.vel[i]),
                "active": np.asarray(traj.active[i]), "world": world_lib.world_to_dict(worlds[i]),
            }  # fmt: skip
    return rows, trajs


def _save_figure_runs(out: Path, figure_runs: dict) -> None:
    arrays, worlds = {}, {}
    for (controller, run), t in figure_runs.items():
        tag = f"{controller}|{run}"
        for k in ("pos", "vel", "active"):
            arrays[f"{tag}|{k}"] = t[k]
        worlds[tag] = t["world"]
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_atomic(out / "figure_runs.npz", buf.getvalue())  # first: every listed run is in it
    write_atomic(out / "figure_worlds.json", json.dumps(worlds))


def _load_figure_runs(out: Path) -> dict:
    if not (out / "figure_runs.npz").exists():
        return {}
    arrays = np.load(out / "figure_runs.npz")
    worlds = json.loads((out / "figure_worlds.json").read_text())
    runs = {}
    for tag, w in worlds.items():
        controller, run = tag.split("|")
        runs[(controller, int(run))] = {
            k: arrays[f"{tag}|{k}"] for k in ("pos", "vel", "active")
        } | {"world": w}
    return runs


def write_outputs(study: Study, out: Path, cols: dict, figure_runs: dict) -> dict:
    """summary.json (keyed by controller, or "<controller>@<FIELD>=<value>" per grid point)
    and figure.png from the runs.csv columns."""
    summary = {}
    labels = point_labels(cols, study.vary) if cols else np.zeros(0, str)
    for controller in study.controllers:
        for point in study.points:
            mask = (
                (cols["controller"] == controller) & (labels == point_label(point))
                if cols
                else np.zeros(0, bool)
            )
            key = summary_key(controller, point)
            summary[key] = metrics.summarise(_select(cols, mask) if cols else {})
    write_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    if figure_runs:
        from goflock_jax import plots

        plots.study_figure(study, figure_runs, out / "figure.png")
    return summary


def format_table(summary: dict) -> str:
    """A plain-text table of a summary, one row per controller."""
    cols = ["D", "CS", "AV", "min_interagent", "min_obstacle", "time_to_goal"]
    width = max([14] + [len(k) + 2 for k in summary])
    head = f"{'controller':<{width}}{'runs':>5}{'success':>9}{'collide':>9}" + "".join(
        f"{c:>18}" for c in cols
    )
    lines = [head, "-" * len(head)]
    for controller, s in summary.items():
        if not isinstance(s, dict) or "n_runs" not in s:
            continue
        cells = []
        for c in cols:
            st = s[c]
            cells.append(
                f"{'n/a':>18}" if st["mean"] is None else f"{st['mean']:>10.2f} ± {st['std']:<5.2f}"
            )
        lines.append(
            f"{controller:<{width}}{s['n_runs']:>5}{s['success_rate']:>9.0%}{s['collision_rate']:>9.0%}"
            + "".join(cells)
        )
    return "\n".join(lines)
