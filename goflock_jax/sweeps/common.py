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
from goflock_jax.params import Config, make_params


def parser(description: str, runs: int) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--out", required=True, help="output folder of the sweep")
    p.add_argument("--runs", type=int, default=runs, help=f"runs per cell (default {runs})")
    p.add_argument("--seed", type=int, default=0, help="study seed (default 0)")
    p.add_argument("--chunk", type=int, default=16, help="scenarios per compiled batch")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a Params or Config field (e.g. t_max=5)")  # fmt: skip
    p.add_argument("--controllers", default=None, metavar="NAME[,NAME...]",
                   help="run only these of the sweep's controllers (default: all)")  # fmt: skip
    p.add_argument("--resume", action="store_true", help="continue an interrupted sweep")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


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
    user_params, user_cfg = _split_settings(_parse_set(args.set))
    param_over.update(user_params)
    cfg_over.update(user_cfg)
    return Study(
        params=make_params(**param_over), cfg=dataclasses.replace(Config(), **cfg_over),
        controllers=controllers, scenario=scenario, n_agents=n_agents, runs=runs,
        seed=args.seed, chunk=max(1, min(args.chunk, runs)),
    )  # fmt: skip


def run_sweep(name: str, args, studies: dict[str, Study], argv=None) -> dict:
    """Run each named study into OUT/<key>/ and write OUT/sweep.json; returns the summaries."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record_path = out / "sweep.json"
    previous = json.loads(record_path.read_text()) if args.resume and record_path.exists() else {}
    summaries, wall = {}, dict(previous.get("wall_s", {}))
    for key, study in studies.items():
        t0 = time.perf_counter()
        summaries[key] = run_study(study, out / key, resume=args.resume, progress=not args.quiet)
        wall[key] = wall.get(key, 0.0) * bool(args.resume) + time.perf_counter() - t0
        print(f"\n== {name}/{key} ({wall[key]:.0f} s)\n{format_table(summaries[key])}")
    argv = sys.argv[1:] if argv is None else list(argv)
    record = {
        "sweep": name,
        "command": f"python -m goflock_jax.sweeps.{name} " + " ".join(argv),
        "studies": list(studies),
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
    record_path.write_text(json.dumps(record, indent=2) + "\n")
    return summaries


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
