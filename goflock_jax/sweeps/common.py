"""Shared command line and bookkeeping of the sweeps: each sweep is a list of named
`experiment.Study` objects, run into ``OUT/<name>/`` with `experiment.run_study` (incremental
``runs.csv``, ``summary.json``, ``figure.png``; ``--resume`` continues an interrupted sweep).
``OUT/sweep.json`` records the command, the measured wall time (summed over resumed sessions)
and the machine."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax

from goflock_jax import world as world_lib
from goflock_jax.cli import _parse_set, _split_settings
from goflock_jax.experiment import Study, format_table, run_study
from goflock_jax.params import COLLISION_RESPONSES, PERCEPTIONS, Config, make_params
from goflock_jax.physics import make_physics

# The reported setting of Experiments 1, 2 and the ablation (and of the readings' defaults):
# each drone's depth map, as the paper's method and simulations use it, and flights that go on
# after a collision with drones that cannot enter an obstacle, as the paper's PyBullet flights
# did (its Table 2 averages every run). The known map runs beside as the perfect-perception
# reference. Each is one value; --perception / --collision switch them.
REPORTED_PERCEPTION = "depth"
REFERENCE_PERCEPTION = "known"
REPORTED_COLLISION = "contact"
# Seeds: the McGuire siphon gain was tuned on study seed TUNING_SEED (runs 0-7 of Experiment
# 1's wall, see controllers.py); every reported sweep is evaluated on EVALUATION_SEED, whose
# worlds (SeedSequence([seed, run])) are disjoint from those.
TUNING_SEED = 0
EVALUATION_SEED = 1

# The paper's three comparisons: scenario, controllers, drones, and the settings each fixes.
EXPERIMENTS = {
    "exp1": dict(scenario="wall", controllers=("mcguire", "goflock"), n_agents=9,
                 params={}, config={}),
    "exp2": dict(scenario="pillars", controllers=("baseline", "goflock"), n_agents=9,
                 params={"phi_max": 2.0}, config={}),
    "ablation": dict(scenario="pillar", controllers=("ablation-1", "ablation-2", "ablation-3"),
                     n_agents=6, params={"tau": 2.0}, config={"n_neighbours": 3}),
}  # fmt: skip


def collision_config(response: str) -> dict:
    """The Config override for a collision response (stop | pass | contact)."""
    if response not in COLLISION_RESPONSES:
        raise ValueError(f"--collision {response!r}; allowed: {list(COLLISION_RESPONSES)}")
    return {"collision_response": response}


def parser(description: str, runs: int, seed: int = 0) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--out", required=True, help="output folder of the sweep")
    p.add_argument("--runs", type=int, default=runs, help=f"runs per cell (default {runs})")
    p.add_argument("--seed", type=int, default=seed, help=f"study seed (default {seed})")
    p.add_argument("--chunk", type=int, default=16, help="scenarios per compiled batch")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a Params or Config field (e.g. t_max=5)")  # fmt: skip
    p.add_argument("--controllers", default=None, metavar="NAME[,NAME...]",
                   help="run only these of the sweep's controllers (default: all)")  # fmt: skip
    p.add_argument("--resume", action="store_true", help="continue an interrupted sweep")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def experiment_parser(description: str, runs: int) -> argparse.ArgumentParser:
    """The parser of Experiments 1, 2 and the ablation: --perception (a comma list, one study
    each, the reported one first) and --collision."""
    p = parser(description, runs, seed=EVALUATION_SEED)
    p.add_argument("--perception", default=f"{REPORTED_PERCEPTION},{REFERENCE_PERCEPTION}",
                   help="perceptions, one study each (default: depth,known)")  # fmt: skip
    p.add_argument("--collision", default=REPORTED_COLLISION,
                   help=f"collision_response (default {REPORTED_COLLISION})")  # fmt: skip
    return p


def perceptions(args) -> list[str]:
    chosen = [x.strip() for x in args.perception.split(",") if x.strip()]
    bad = [x for x in chosen if x not in PERCEPTIONS]
    if bad or not chosen:
        raise ValueError(f"--perception {args.perception!r}; allowed: {list(PERCEPTIONS)}")
    return chosen


def experiment_study(args, experiment: str, runs: int, params=None, config=None) -> Study:
    """A Study of one of the paper's comparisons (EXPERIMENTS), with ``params`` / ``config``
    on top of its fixed settings (then the user's --set)."""
    e = EXPERIMENTS[experiment]
    return make_study(
        args, e["scenario"], e["controllers"], n_agents=e["n_agents"], runs=runs,
        params={**e["params"], **(params or {})}, config={**e["config"], **(config or {})},
    )  # fmt: skip


def experiment_studies(args, experiment: str) -> dict[str, Study]:
    """One study per --perception, keyed "<scenario>-<perception>", with --collision."""
    scenario = EXPERIMENTS[experiment]["scenario"]
    return {
        f"{scenario}-{perception}": experiment_study(
            args,
            experiment,
            args.runs,
            config={"perception": perception, **collision_config(args.collision)},
        )  # fmt: skip
        for perception in perceptions(args)
    }


def make_study(
    args, scenario: str, controllers: tuple[str, ...], n_agents: int, runs: int,
    params: dict | None = None, config: dict | None = None,
) -> Study:  # fmt: skip
    """A Study of the sweep's fixed settings, then the user's ``--set`` overrides."""
    if args.controllers:
        chosen = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
        unknown = [c for c in chosen if c not in controllers]
        if unknown or not chosen:
            raise ValueError(f"--controllers {args.controllers!r}; this sweep runs {controllers}")
        controllers = chosen
    param_over, cfg_over = dict(params or {}), dict(config or {})
    cfg_over.setdefault("grid_shape", world_lib.SCENARIO_GRID[scenario])
    user_params, user_physics, user_cfg = _split_settings(_parse_set(args.set))
    param_over.update(user_params)
    cfg_over.update(user_cfg)
    return Study(
        params=make_params(**param_over), cfg=dataclasses.replace(Config(), **cfg_over),
        controllers=controllers, scenario=scenario, n_agents=n_agents, runs=runs,
        seed=args.seed, chunk=max(1, min(args.chunk, runs)), physics=make_physics(**user_physics),
    )  # fmt: skip


def run_sweep(name: str, args, studies: dict[str, Study], argv=None) -> dict:
    """Run each named study into OUT/<key>/ and write OUT/sweep.json after each; returns the
    summaries."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record_path = out / "sweep.json"
    previous = json.loads(record_path.read_text()) if args.resume and record_path.exists() else {}
    summaries, wall = {}, dict(previous.get("wall_s", {}))
    argv = sys.argv[1:] if argv is None else list(argv)
    for key, study in studies.items():
        t0 = time.perf_counter()
        summaries[key] = run_study(study, out / key, resume=args.resume, progress=not args.quiet)
        wall[key] = wall.get(key, 0.0) * bool(args.resume) + time.perf_counter() - t0
        print(f"\n== {name}/{key} ({wall[key]:.0f} s)\n{format_table(summaries[key])}")
        _write_record(record_path, name, argv, studies, wall)
    return summaries


def _write_record(path: Path, name: str, argv, studies, wall) -> None:
    record = {
        "sweep": name,
        "command": f"python -m goflock_jax.sweeps.{name} " + " ".join(argv),
        "studies": list(studies),
        "finished": [k for k in studies if k in wall],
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


def main_guard(fn, argv=None) -> int:
    from goflock_jax import use_all_cores
    from goflock_jax.extras import MissingExtra

    use_all_cores()  # as the goflock command: one CPU device per core
    try:
        fn(argv)
    except (ValueError, MissingExtra) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0
