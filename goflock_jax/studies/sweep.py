"""Studies as declarative files: a sweep file (TOML, see docs/sweeps.md) names its cells, each
one `experiment.Study` run into ``OUT/<cell>/`` with `experiment.run_study` (incremental
``runs.csv``, ``summary.json``, ``figure.png``; ``resume`` continues an interrupted sweep, or
extends it to more runs or controllers).
``OUT/sweep.json`` records the command, the measured wall time per cell (summed over resumed
sessions) and the machine.

    goflock sweep sweeps/exp2.toml [--out DIR] [--runs N] [--resume] [--set FIELD=VALUE]

Every key and value of the file is checked, and every cell built and validated, before the
first cell compiles.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import itertools
import json
import os
import platform
import time
import tomllib
from pathlib import Path

import jax

from goflock_jax import geometry, scenarios
from goflock_jax import world as world_lib
from goflock_jax.checks import check_delta
from goflock_jax.experiment import Study, format_table, resume_key, run_study, write_atomic
from goflock_jax.params import (
    CONTROLLERS,
    PlannerConfig,
    load_params,
    make_config,
    make_params,
    params_to_dict,
    validate_config,
    with_settings,
)
from goflock_jax.physics import make_physics, validate_physics
from goflock_jax.settings import parse_set, split_settings
from goflock_jax.variation import check_variation, grid

KIND = {str: "a string", int: "an integer", list: "a list", dict: "a table"}
DEFAULT_CHUNK = 16  # scenarios per compiled batch (at most a cell's runs)

# The keys of a sweep file and of its cells, with their types (the text says what each is).
TOP_KEYS = {
    "name": (str, "the study's name (default: the file name); OUT defaults to results/NAME"),
    "description": (str, "what the study measures"),
    "runs": (int, "runs per cell (each cell may override; --runs overrides all)"),
    "seed": (int, "study seed (each cell may override)"),
    "chunk": (int, f"scenarios per compiled batch (default {DEFAULT_CHUNK})"),
    "page": (
        str,
        "the page the sweep feeds: 'results' (default, docs/results.md) or "
        "'robustness' (docs/robustness.md, studies.robustness)",
    ),
    "parts": (dict, "named fragments of cells, merged into the cells that list them"),
    "cells": (dict, "the cells, in run order: [cells.KEY] tables"),
    "cross": (
        list,
        'lists of part names: a cell "A/B/..." of parts [A, B, ...] for every '
        "combination, after the [cells] tables",
    ),
}
CELL_KEYS = {
    "parts": (list, "names of [parts.NAME] merged in order before the cell's own keys"),
    "scenario": (str, f"a generated scenario, one of {sorted(scenarios.SCENARIOS)}"),
    "worlds": (list, "world files (JSON), paths relative to the sweep file"),
    "controllers": (list, f"controller names, of {list(CONTROLLERS)}"),
    "agents": (int, "drones per generated scenario (default: the scenario's)"),
    "runs": (int, "runs of this cell (per world file)"),
    "seed": (int, "study seed of this cell"),
    "gains": (str, "a gains file (JSON, goflock tune's output), relative to the sweep file"),
    "settings": (dict, "Params / Config fields by their --set names (camera.width dotted)"),
    "vary": (
        dict,
        "{Physics field: [values]}: every run flies at each value (a grid over "
        "several fields), in one compiled program",
    ),
    "randomize": (dict, "{Physics field: [lo, hi]}: each run draws its own value, uniform"),
    "report": (str, "the results-page entry this cell feeds (e.g. exp2:reported)"),
    "figure": (str, "copy this cell's figure.png to docs/results/FIGURE.png"),
    "same_as": (str, "SWEEP/CELL of another sweep that runs the identical study"),
}
PART_KEYS = {k: v for k, v in CELL_KEYS.items() if k != "parts"}
PAGES = ("results", "robustness")


@dataclasses.dataclass(frozen=True)
class Cell:
    """One cell of a sweep: its study and where it feeds the results page."""

    key: str
    study: Study
    report: str | None = None
    figure: str | None = None
    same_as: str | None = None


@dataclasses.dataclass(frozen=True)
class Sweep:
    name: str
    path: Path
    description: str
    runs: int
    cells: dict[str, Cell]


def _check_keys(where: str, table: dict, allowed: dict) -> None:
    for key, value in table.items():
        if key not in allowed:
            raise ValueError(f"{where}: unknown key {key!r}; allowed: {list(allowed)}")
        kind = allowed[key][0]
        ok = isinstance(value, kind) and not (kind is int and isinstance(value, bool))
        if not ok:
            raise ValueError(f"{where}: {key} = {value!r} must be {KIND[kind]} ({allowed[key][1]})")
        if kind is list and key != "cross" and not all(isinstance(x, str) for x in value):
            raise ValueError(f"{where}: {key} = {value!r} must be a list of strings")
        if kind is int and value < 1 and key != "seed":
            raise ValueError(f"{where}: {key} = {value} must be an integer >= 1")


def cell_specs(where: str, top: dict) -> dict:
    """The file's cells, unmerged: its [cells.KEY] tables, then one cell per combination of
    the ``cross`` lists of part names (key "A/B", parts [A, B])."""
    specs = dict(top.get("cells", {}))
    cross = top.get("cross", [])
    if not isinstance(cross, list) or not all(
        isinstance(names, list) and names and all(isinstance(n, str) for n in names)
        for names in cross
    ):
        raise ValueError(f"{where}: cross = {cross!r} must be a list of lists of part names")
    for combo in itertools.product(*cross) if cross else []:
        key = "/".join(combo)
        if key in specs:
            raise ValueError(f"{where}: cross makes the cell {key!r}, which [cells] has too")
        specs[key] = {"parts": list(combo)}
    return specs


def _merge(where: str, parts: dict, cell: dict) -> dict:
    """The cell's parts in order, then its own keys; ``settings`` merge field by field."""
    merged: dict = {}
    for name in cell.get("parts", []):
        if name not in parts:
            raise ValueError(f"{where}: parts: unknown part {name!r}; defined: {list(parts)}")
    layers = [parts[name] for name in cell.get("parts", [])] + [cell]
    for layer in layers:
        for key, value in layer.items():
            if key in ("settings", "vary", "randomize"):
                merged[key] = {**merged.get(key, {}), **value}
            elif key != "parts":
                merged[key] = value
    return merged


def _flatten_settings(settings: dict, prefix: str = "") -> dict:
    """{"camera": {"width": 96}} -> {"camera.width": 96}, as --set camera.width=96."""
    flat = {}
    for key, value in settings.items():
        if isinstance(value, dict):
            flat.update(_flatten_settings(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _build_cell(
    where: str, base: Path, spec: dict, top: dict, user: dict, runs: int | None, controllers
) -> Study:
    """The Study of one merged cell ``spec`` (``where`` names it in errors)."""
    scenario, worlds = spec.get("scenario"), spec.get("worlds")
    if (scenario is None) == (worlds is None):
        raise ValueError(f"{where}: give exactly one of scenario = NAME or worlds = [FILE, ...]")
    if scenario is not None and scenario not in scenarios.SCENARIOS:
        raise ValueError(
            f"{where}: scenario = {scenario!r}; allowed: {sorted(scenarios.SCENARIOS)}"
        )
    world_files = tuple(str((base / w).resolve()) for w in worlds or ())
    for f in world_files:
        if not Path(f).exists():
            raise ValueError(f"{where}: worlds: no such file {f}")
    chosen = tuple(spec.get("controllers", ["goflock"]))
    bad = [c for c in chosen if c not in CONTROLLERS]
    if bad or not chosen:
        raise ValueError(f"{where}: controllers = {list(chosen)}; allowed: {list(CONTROLLERS)}")
    if controllers:
        unknown = [c for c in controllers if c not in chosen]
        if unknown:
            raise ValueError(f"--controllers {','.join(controllers)}: this cell runs {chosen}")
        chosen = tuple(controllers)
    try:
        param_over, physics_over, cfg_over = split_settings(
            _flatten_settings(spec.get("settings", {}))
        )
    except ValueError as err:
        raise ValueError(f"{where}: settings: {err}") from None
    user_params, user_physics, user_cfg = user
    param_over.update(user_params)
    physics_over.update(user_physics)
    cfg_over.update(user_cfg)
    if scenario is not None:
        cfg_over.setdefault("planner.grid_shape", scenarios.SCENARIO_GRID[scenario])
    else:
        cell_size = cfg_over.get("planner.grid_cell", PlannerConfig.grid_cell)
        shapes = [
            geometry.grid_shape_for_bounds(world_lib.load_world(f).bounds, cell_size)
            for f in world_files
        ]
        cfg_over.setdefault(
            "planner.grid_shape", tuple(max(s[i] for s in shapes) for i in range(3))
        )
    n_runs = runs if runs is not None else spec.get("runs", top.get("runs"))
    if n_runs is None:
        raise ValueError(f"{where}: no runs (set runs = N at the top or in the cell)")
    seed = spec.get("seed", top.get("seed", 0))
    agents = spec.get("agents")
    try:
        gains = params_to_dict(load_params(base / spec["gains"])) if "gains" in spec else {}
        params = make_params(**{**gains, **param_over})
        cfg = make_config(cfg_over)
        physics = make_physics(**physics_over)
        for c in chosen:
            validate_config(with_settings(cfg, controller=c), n_agents=agents)
        check_delta(params, cfg)
        validate_physics(physics, cfg)
        vary, randomize = check_variation(
            spec.get("vary", {}), spec.get("randomize", {}), fixed=physics_over
        )
    except (ValueError, TypeError) as err:
        raise ValueError(f"{where}: {err}") from None
    chunk = top.get("chunk", DEFAULT_CHUNK)
    points = len(grid(vary))
    return Study(
        params=params, cfg=cfg, physics=physics, controllers=chosen, scenario=scenario,
        world_files=world_files, n_agents=agents, runs=n_runs, seed=seed, vary=vary,
        randomize=randomize, chunk=max(1, min(chunk, n_runs * max(1, len(world_files)) * points)),
    )  # fmt: skip


def load_sweep(
    path: str | Path,
    runs: int | None = None,
    sets: list[str] | tuple[str, ...] = (),
    cells: str | None = None,
    controllers: str | None = None,
) -> Sweep:
    """Read and check a sweep file; every cell's Study is built (nothing compiles).

    runs         overrides every cell's runs
    sets         FIELD=VALUE overrides on top of every cell's settings
    cells        run only the cells matching these comma-separated patterns (fnmatch)
    controllers  run only these of each cell's controllers (comma-separated)
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"sweep file {path}: no such file")
    try:
        top = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from None
    _check_keys(str(path), top, TOP_KEYS)
    if top.get("page", "results") not in PAGES:
        raise ValueError(f"{path}: page = {top['page']!r}; allowed: {list(PAGES)}")
    if runs is not None and runs < 1:
        raise ValueError(f"--runs {runs} must be an integer >= 1")
    parts = top.get("parts", {})
    for name, part in parts.items():
        if not isinstance(part, dict):
            raise ValueError(f"{path}: parts.{name} must be a table")
        _check_keys(f"{path}: parts.{name}", part, PART_KEYS)
    specs = cell_specs(str(path), top)
    if not specs:
        raise ValueError(f"{path}: no cells (add [cells.KEY] tables or cross = [[...], ...])")
    keys = list(specs)
    if cells is not None:
        patterns = [p.strip() for p in cells.split(",") if p.strip()]
        keys = [k for k in keys if any(fnmatch.fnmatchcase(k, p) for p in patterns)]
        if not keys:
            raise ValueError(f"--cells {cells!r} matches no cell of {path}; cells: {list(specs)}")
    chosen = tuple(c.strip() for c in (controllers or "").split(",") if c.strip())
    try:
        user = split_settings(parse_set(list(sets)))
    except ValueError as err:
        raise ValueError(f"--set: {err}") from None
    built = {}
    for key in keys:
        where = f"{path}: cells.{key}"
        if not isinstance(specs[key], dict):
            raise ValueError(f"{where} must be a table")
        _check_keys(where, specs[key], CELL_KEYS)
        spec = _merge(where, parts, specs[key])
        study = _build_cell(where, path.parent, spec, top, user, runs, chosen)
        built[key] = Cell(key, study, spec.get("report"), spec.get("figure"), spec.get("same_as"))
    return Sweep(
        name=top.get("name", path.stem), path=path, description=top.get("description", ""),
        runs=top.get("runs", 0), cells=built,
    )  # fmt: skip


def run_sweep(
    sweep: Sweep, out: str | Path, resume: bool = False, progress: bool = True, command=""
) -> dict:
    """Run each cell into OUT/<key>/ and write OUT/sweep.json after each; returns the
    summaries by cell."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    record_path = out / "sweep.json"
    previous = json.loads(record_path.read_text()) if resume and record_path.exists() else {}
    summaries, wall = {}, dict(previous.get("wall_s", {}))
    for key, cell in sweep.cells.items():
        t0 = time.perf_counter()
        if resume:
            _add_controllers(cell.study, out / key)
        summaries[key] = run_study(cell.study, out / key, resume=resume, progress=progress)
        wall[key] = wall.get(key, 0.0) * bool(resume) + time.perf_counter() - t0
        if summaries[key]:  # empty on the worker processes of a multi-process run
            print(f"\n== {sweep.name}/{key} ({wall[key]:.0f} s)\n{format_table(summaries[key])}")
        _write_record(record_path, sweep, command, wall)
    return summaries


def _add_controllers(study: Study, folder: Path) -> None:
    """--resume with more controllers than FOLDER's study flew, all else the same: its
    study.json is given the longer list, so that `run_study` resumes it and flies only the
    added controllers' runs (the rows there stay). Any other difference is left to
    run_study's check. On one process only, where nothing else reads study.json meanwhile."""
    path = folder / "study.json"
    if jax.process_count() > 1 or not path.exists():
        return
    previous = json.loads(path.read_text())
    wanted = json.loads(json.dumps(study.describe()))
    added = {**previous, "controllers": wanted["controllers"]}
    more = set(previous.get("controllers", [])) < set(wanted["controllers"])
    if more and resume_key(added) == resume_key(wanted):
        write_atomic(path, json.dumps(added, indent=2) + "\n")


def _write_record(path: Path, sweep: Sweep, command: str, wall: dict) -> None:
    record = {
        "sweep": sweep.name,
        "file": str(sweep.path),
        "command": command,
        "studies": list(sweep.cells),
        "finished": [k for k in sweep.cells if k in wall],
        "wall_s": wall,
        "wall_s_total": float(sum(wall.values())),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "jax": jax.__version__,
            "backend": jax.default_backend(),
        },
    }
    path.write_text(json.dumps(record, indent=2) + "\n")


def report_index(sweep_dir: str | Path) -> dict:
    """{"report entry": Cell-like dict} over every sweep file in ``sweep_dir`` that feeds the
    results page (``page = "results"``, the default): for each cell
    with ``report = ...``, its sweep name, key, figure and same_as; plus "_sweeps", the sweep
    names with their runs per cell, in file order. Reads the files only (builds no Study)."""
    index: dict = {"_sweeps": {}}
    for path in sorted(Path(sweep_dir).glob("*.toml")):
        top = tomllib.loads(path.read_text())
        if top.get("page", "results") != "results":
            continue
        name = top.get("name", path.stem)
        index["_sweeps"][name] = top.get("runs", 0)
        parts = top.get("parts", {})
        for key, spec in cell_specs(str(path), top).items():
            merged = _merge(f"{path}: cells.{key}", parts, spec)
            entry = {
                "sweep": name, "cell": key, "figure": merged.get("figure"),
                "same_as": merged.get("same_as"),
            }  # fmt: skip
            if merged.get("report"):
                index[merged["report"]] = entry
            if merged.get("figure"):
                index.setdefault("_figures", []).append(entry)
    return index
