"""The robustness page (docs/robustness.md) from a robustness sweep's outputs.

    python -m goflock_jax.studies.robustness [--results results/robustness [DIR ...]]
        [--sweep sweeps/robustness.toml] [--out docs/robustness.md]

A robustness sweep (``page = "robustness"``, docs/sweeps.md) has one cell per world and factor,
each varying one Physics field (``vary``) for every controller. With ``--results`` every cell's
runs.csv and study.json are reduced to DATA (OUT's folder/robustness/data.json: per world,
factor, controller and value the run count, the successes with their Wilson 95 % interval,
and CS and AV over every run with their Student-t 95 % interval); the page and one figure per
factor (OUT's folder/robustness/FACTOR.png: success, CS and AV against the factor, one curve per
controller with its 95 % band, one row of panels per world) are then built from DATA alone,
so every number on the page comes from that file. Nothing is specific to a factor: a new
``[cells."WORLD/FIELD"]`` block of the sweep file is a new figure.

A factor is the varied field plus the cell's other Physics fields that are not at their
defaults: a cell varying ``pos_noise_std`` with ``comm_hz = 10`` is the factor
"pos_noise_std @ comm_hz=10", its own figure beside the plain "pos_noise_std".

Several results folders (the same sweep file run again with other ``--controllers`` or more
``--runs`` into another ``--out``) merge cell by cell: a point (world, factor, controller,
value) present in several takes each run id once, and only when their study.json agree on all
but the controllers and the run count; the page's header lists each folder's command.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path

import numpy as np

from goflock_jax import metrics
from goflock_jax.experiment import read_runs, resume_key
from goflock_jax.physics import PHYSICS_UNITS, default_physics, physics_to_dict
from goflock_jax.studies.report import LABEL, wilson
from goflock_jax.studies.sweep import _merge, cell_specs
from goflock_jax.variation import value_text

# The paper's hardware operating point (UWB positions: ~0.5 m noise, shared at 10 Hz), marked
# on the figure of a factor that is one of these fields.
OPERATING_POINT = {"pos_noise_std": 0.5, "comm_hz": 10.0}
METRICS = ("success", "CS", "AV")
METRIC_TEXT = {
    "success": "success rate (arrived, no collision; Wilson 95 % CI)",
    "CS": "CS, cosine similarity of velocities (every run; t 95 % CI)",
    "AV": "AV, average speed (m/s; every run; t 95 % CI)",
}


def _cells(sweep_path: Path) -> dict[str, dict]:
    """The sweep file's cells, merged with their parts (read only; nothing is built)."""
    top = tomllib.loads(sweep_path.read_text())
    parts = top.get("parts", {})
    specs = cell_specs(str(sweep_path), top)
    return {key: _merge(key, parts, spec) for key, spec in specs.items()}


def factor_label(field: str, physics: dict) -> str:
    """The factor of a cell varying ``field`` whose other Physics fields are ``physics``
    (study.json's): the field, then " @ " and every field not at its default."""
    defaults = physics_to_dict(default_physics())
    fixed = [
        f"{k}={value_text(v)}"
        for k, v in physics.items()
        if k != field and k in defaults and np.float32(v) != np.float32(defaults[k])
    ]
    return field + (" @ " + ", ".join(fixed) if fixed else "")


def factor_field(factor: str) -> str:
    """The varied Physics field of a factor label."""
    return factor.split(" @ ")[0]


def figure_name(factor: str) -> str:
    """The figure's file name of a factor: "pos_noise_std @ comm_hz=10" ->
    "pos_noise_std@comm_hz=10.png" (no spaces or commas in the Markdown link)."""
    return factor.replace(" @ ", "@").replace(", ", "+") + ".png"


def point_key(world: str, factor: str, controller: str, value) -> str:
    return f"{world}|{factor}|{controller}|{value_text(value)}"


def _folders(results) -> list[Path]:
    """RESULTS as a list of folders (one path or several)."""
    return [Path(r) for r in ([results] if isinstance(results, (str, Path)) else results)]


def _record(folder: Path) -> dict:
    """A results folder's sweep.json: its command, total wall time and machine."""
    path = folder / "sweep.json"
    rec = json.loads(path.read_text()) if path.exists() else {}
    return {"folder": str(folder), "command": rec.get("command", ""),
            "wall_s": rec.get("wall_s_total"), "machine": rec.get("machine", {})}  # fmt: skip


def _comparable(normalised: dict) -> dict:
    """What two folders' study.json must share for a point present in both to merge: all but
    the controllers, the run count (run r is the same flight at any count) and the varied
    values (run r at a value is the same flight whatever the cell's other values). From a
    study.json read as --resume reads it (``experiment.resume_key``: older files normalised,
    the kernels left out: they give the same numbers)."""
    same = dict(normalised)
    del same["controllers"], same["vary"]
    same["config"] = {k: v for k, v in same["config"].items() if k != "controller"}
    return same


def _difference(a, b, name=""):
    """(dotted field, value in a, value in b) of the first field where a and b differ, or
    None when they are equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in list(a) + [k for k in b if k not in a]:
            found = _difference(a.get(key), b.get(key), f"{name}.{key}" if name else key)
            if found:
                return found
        return None
    return None if a == b else (name, a, b)


def collect(results, sweep_path: Path) -> dict:
    """DATA of the sweep's outputs in RESULTS, one folder or several (the cells that have run
    in each). The folders' cells merge: a point (world, factor, controller, value) in several
    folders takes each run id once (the first folder's row), and only from folders whose
    study.json agree (`_comparable`); otherwise a ValueError names both and the field."""
    folders = _folders(results)
    top = tomllib.loads(sweep_path.read_text())
    data = {"sweep": top.get("name", sweep_path.stem), "target_runs": top.get("runs"),
            "worlds": [], "factors": {}, "controllers": [], "cells": {}, "points": {},
            "records": [_record(f) for f in folders]}  # fmt: skip
    runs: dict[str, dict] = {}  # point key -> {run id: (success, CS, AV)}
    owner: dict[str, tuple] = {}  # point key -> (the cell folder first holding it, _comparable)
    rows: dict[str, dict] = {}  # the cells table: label -> a cell's settings and point keys
    flown_controllers: dict[str, set] = {}  # cell key -> the controllers any folder flew
    specs = _cells(sweep_path)
    for key in specs:
        for results_folder in folders:
            folder = results_folder / key
            if not (folder / "study.json").exists():
                continue
            study = json.loads((folder / "study.json").read_text())
            if len(study.get("vary", {})) != 1:
                raise ValueError(
                    f"{folder}: a robustness cell varies exactly one Physics field (vary = {{ "
                    f"FIELD = [values] }}); this one varies {list(study.get('vary', {}))}"
                )
            ((field, values),) = study["vary"].items()
            factor = factor_label(field, study["physics"])
            world = study["scenario"] or ",".join(Path(f).name for f in study["world_files"])
            cfg = study["config"]
            normalised = resume_key(study)
            settings = {
                "world": world, "factor": factor, "agents": study["n_agents"],
                "perception": cfg["perception"], "collision_response": cfg["collision_response"],
                "t_max": cfg["t_max"], "phi_max": study["params"]["phi_max"],
                "physics": normalised["physics"],  # an older folder's, defaults filled in
                "randomize": study.get("randomize", {}),
            }  # fmt: skip
            # the same cell from another folder is the same row, unless it flew other settings
            label = next(
                (k for k, r in rows.items() if r["key"] == key and r["settings"] == settings),
                key if key not in rows else f"{key} ({results_folder})",
            )
            row = rows.setdefault(label, {"key": key, "settings": settings, "points": []})
            data["worlds"] += [world] if world not in data["worlds"] else []
            data["controllers"] += [c for c in study["controllers"] if c not in data["controllers"]]
            flown_controllers.setdefault(key, set()).update(study["controllers"])
            known = data["factors"].setdefault(factor, [])
            data["factors"][factor] = sorted(set(known) | set(values))
            cols = read_runs(folder / "runs.csv")
            same = _comparable(normalised)
            for controller in study["controllers"]:
                for value in values:
                    point = point_key(world, factor, controller, value)
                    if point in owner:
                        _check_mergeable(owner[point], (folder, same), controller, field, value)
                    owner.setdefault(point, (folder, same))
                    row["points"] += [point] if point not in row["points"] else []
                    mask = (cols["controller"] == controller) & (
                        cols[field].astype(np.float32) == np.float32(value)
                    ) if cols else np.zeros(0, bool)  # fmt: skip
                    flown = runs.setdefault(point, {})
                    for i in np.flatnonzero(mask):
                        run = int(cols["run"][i])
                        flown.setdefault(run, (cols["success"][i], cols["CS"][i], cols["AV"][i]))
    for point, flown in runs.items():
        data["points"][point] = _point([flown[r] for r in sorted(flown)])
    for label, row in rows.items():
        counts = sorted({data["points"][p]["n"] for p in row["points"]})
        text = counts[0] if len(counts) == 1 else f"{counts[0]} to {counts[-1]}"
        data["cells"][label] = {**row["settings"], "runs": text}
    # what the sweep file asks for that no folder has flown (the page says so)
    data["not_flown"] = {
        "cells": [k for k in specs if k not in flown_controllers],
        "controllers": {
            k: missing for k, flown in flown_controllers.items()
            if (missing := [c for c in specs[k].get("controllers", []) if c not in flown])
        },
    }  # fmt: skip
    return data


def _check_mergeable(first: tuple, other: tuple, controller: str, field: str, value) -> None:
    """A point held by two folders merges only when their studies agree (`_comparable`)."""
    (folder_a, same_a), (folder_b, same_b) = first, other
    found = _difference(same_a, same_b)
    if found:
        name, a, b = found
        raise ValueError(
            f"{folder_a} and {folder_b} both hold {controller} at {field} = {value_text(value)}, "
            f"but their study.json differ in {name} ({a!r} and {b!r}): runs of one point merge "
            "only from the same study (all but the controllers and the run count may differ)"
        )


def _point(flown: list) -> dict:
    """The counts and intervals of one point from its runs' (success, CS, AV)."""
    n = len(flown)
    success, cs, av = (np.array(col) for col in zip(*flown, strict=True)) if n else ([],) * 3
    k = int(np.sum(success)) if n else 0
    return {
        "n": n, "successes": k, "success_rate": k / n if n else None,
        "success_ci": list(wilson(k, n)) if n else [None, None],
        "CS": metrics.mean_std_ci(cs), "AV": metrics.mean_std_ci(av),
    }  # fmt: skip


def _series(data: dict, world: str, factor: str, controller: str, metric: str):
    """x, mean, lo, hi of one curve (points without runs left out)."""
    xs, mean, lo, hi = [], [], [], []
    for value in data["factors"][factor]:
        p = data["points"].get(point_key(world, factor, controller, value))
        if not p or not p["n"]:
            continue
        if metric == "success":
            m, (a, b) = p["success_rate"], p["success_ci"]
        else:
            s = p[metric]
            if s["mean"] is None:
                continue
            m, (a, b) = s["mean"], s["ci95"]
        xs.append(value)
        mean.append(m)
        lo.append(a)
        hi.append(b)
    return np.array(xs), np.array(mean), np.array(lo), np.array(hi)


def factor_text(factor: str) -> str:
    """The factor's label with the varied field's unit: "pos_noise_std (m) @ comm_hz=10"."""
    field, _, rest = factor.partition(" @ ")
    unit = PHYSICS_UNITS.get(field)
    text = f"{field} ({unit})" if unit and unit != "1" else field
    return text + (f" @ {rest}" if rest else "")


def figure(data: dict, factor: str, path: Path) -> None:
    """Success, CS and AV against ``factor``: a row of panels per world, a curve per
    controller with its 95 % band, the paper's operating point dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    worlds = [w for w in data["worlds"] if any(
        c["world"] == w and c["factor"] == factor for c in data["cells"].values())]  # fmt: skip
    fig, axes = plt.subplots(
        len(worlds), len(METRICS), figsize=(4 * len(METRICS), 2.8 * len(worlds)), squeeze=False
    )
    for row, world in enumerate(worlds):
        for col, metric in enumerate(METRICS):
            ax = axes[row, col]
            for controller in data["controllers"]:
                x, m, lo, hi = _series(data, world, factor, controller, metric)
                if not len(x):
                    continue
                (line,) = ax.plot(x, m, "o-", label=LABEL.get(controller, controller), ms=4)
                ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
            if factor_field(factor) in OPERATING_POINT:
                paper = "paper (UWB 0.5 m, 10 Hz)"
                x = OPERATING_POINT[factor_field(factor)]
                ax.axvline(x, color="0.4", ls="--", lw=1, label=paper)
            if metric == "success":
                ax.set_ylim(-0.03, 1.03)
            ax.set_title(f"{world}: {metric}", fontsize=10)
            ax.set_xlabel(factor_text(factor_field(factor)))
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(s: dict) -> str:
    if s["mean"] is None:
        return "n/a"
    lo, hi = s["ci95"]
    return f"{s['mean']:.2f} [{lo:.2f}, {hi:.2f}]"


def _runs_text(data: dict) -> str:
    counts = sorted({p["n"] for p in data["points"].values()})
    if not counts:
        return "no runs"
    return f"{counts[0]} runs per point" if len(counts) == 1 else (
        f"{counts[0]} to {counts[-1]} runs per point")  # fmt: skip


def _record_text(record: dict) -> str:
    """A results folder's command, with its wall time and machine when recorded."""
    wall, machine = record.get("wall_s"), record.get("machine", {})
    return f"`{record.get('command') or 'not recorded'}`" + (
        f", {wall / 60:.1f} min on {machine.get('cpu_count')} CPU cores "
        f"(jax {machine.get('jax')})" if wall else "")  # fmt: skip


def _records_text(records: list[dict]) -> str:
    if len(records) == 1:
        return "Command: " + _record_text(records[0])
    return "Commands, one per results folder: " + "; ".join(
        f"`{r['folder']}`: {_record_text(r)}" for r in records
    )


def _not_flown_text(not_flown: dict) -> list[str]:
    """The page's lines on the sweep file's cells and controllers that no folder has flown."""
    parts = []
    if not_flown.get("cells"):
        parts.append("the cells " + ", ".join(not_flown["cells"]))
    by_missing: dict[tuple, list] = {}
    for key, missing in (not_flown.get("controllers") or {}).items():
        by_missing.setdefault(tuple(missing), []).append(key)
    for missing, keys in by_missing.items():
        parts.append(", ".join(LABEL.get(c, c) for c in missing) + " in " + ", ".join(keys))
    if not parts:
        return []
    return ["**Not flown yet** (the sweep file has them): " + "; ".join(parts) + ".", ""]


def build(data: dict, figures: str) -> str:
    """The page's Markdown from DATA; ``figures`` is the figures' folder relative to it."""
    runs = _runs_text(data)
    # one record per results folder (a data file from before several folders: its own keys)
    records = data.get("records") or [data]
    lines = [
        "# Robustness: success, CS and AV against the realism factors",
        "",
        f"Generated by `python -m goflock_jax.studies.robustness` from `{figures}/data.json` "
        f"(the outputs of `goflock sweep sweeps/{data['sweep']}.toml`, reduced); do not edit by "
        "hand. Each factor is one Physics field varied over its values in one compiled program "
        "(`vary`, docs/sweeps.md), the others at the cell's values; run r is the same world and "
        "noise key at every value and for every controller. Success: arrived without any "
        "collision, Wilson 95 % interval. CS and AV: over every run (a run that never arrives "
        "is measured to its last tick), Student-t 95 % interval. The dashed line is the paper's "
        "hardware operating point (UWB positions with ~0.5 m noise at 10 Hz) where the factor "
        "is one of those.",
        "",
        f"To regenerate: `goflock sweep sweeps/{data['sweep']}.toml --out DIR` (`--resume "
        "--runs N` extends its cells to N runs, `--resume --controllers ...` to more of the "
        "file's controllers), then `python -m goflock_jax.studies.robustness --results DIR`. "
        "Other controllers or runs can also fly into a second folder (`--out DIR2 --controllers "
        "olfati-saber,vasarhelyi`) and `--results DIR DIR2` merges the folders cell by cell: a "
        "point in both takes each run id once, and only when their study.json agree on all but "
        "the controllers and the run count.",
        "",
        f"**This run: {runs}** (the sweep file's target: {data['target_runs']} per point). "
        + _records_text(records) + ". The settings each cell flew:",
        "",
    ]  # fmt: skip
    counts = [p["n"] for p in data["points"].values()]
    changed = any("--set" in (r.get("command") or "") for r in records)
    if not counts or min(counts) < (data["target_runs"] or 0) or changed:
        lines[-2] = (
            "**These runs are below the sweep file's target or changed its settings (`--set` "
            "above): they test this page's generator and are not the study's results.** "
            + lines[-2]
        )
    lines += _not_flown_text(data.get("not_flown") or {})
    lines += [
        "| cell | world | factor | perception | collision response | t_max (s) | φmax (m/s) "
        "| drones | runs per point |",
        "|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for key, c in data["cells"].items():
        lines.append(
            f"| {key} | {c['world']} | {c['factor']} | {c['perception']} | "
            f"{c['collision_response']} | {c['t_max']:g} | {c['phi_max']:g} | "
            f"{c['agents'] if c['agents'] is not None else 'file'} | {c['runs']} |"
        )
    lines.append("")
    for factor, values in data["factors"].items():
        image = f"![{factor}]({figures}/{figure_name(factor)})"
        lines += [f"## {factor_text(factor)}", "", image, ""]
        lines += [
            "| world | controller | " + factor_field(factor) + " | runs | success | CS | AV |",
            "|---|---|---|---|---|---|---|",
        ]
        shown = []
        for world in data["worlds"]:
            for controller in data["controllers"]:
                first = last = None
                for value in values:
                    p = data["points"].get(point_key(world, factor, controller, value))
                    if not p or not p["n"]:
                        continue
                    lo, hi = p["success_ci"]
                    lines.append(
                        f"| {world} | {LABEL.get(controller, controller)} | {value_text(value)} "
                        f"| {p['n']} | {p['successes']}/{p['n']} [{100 * lo:.0f}, "
                        f"{100 * hi:.0f}] % | {_fmt(p['CS'])} | {_fmt(p['AV'])} |"
                    )
                    first = first or (value, p)
                    last = (value, p)
                if first and last[0] != first[0]:
                    shown.append(_change_text(world, controller, factor, first, last))
        lines += ["", *shown, ""] if shown else [""]
    return "\n".join(lines).rstrip() + "\n"


def _change_text(world, controller, factor, first, last) -> str:
    """One measured sentence: success from the lowest to the highest value, and whether the
    two Wilson intervals are apart."""
    (v0, p0), (v1, p1) = first, last
    apart = p1["success_ci"][1] < p0["success_ci"][0] or p0["success_ci"][1] < p1["success_ci"][0]
    return (
        f"- {world}, {LABEL.get(controller, controller)}: success {p0['successes']}/{p0['n']} at "
        f"{factor_field(factor)} = {value_text(v0)}, {p1['successes']}/{p1['n']} at "
        f"{value_text(v1)} "
        f"({'intervals apart' if apart else 'intervals overlap: no difference shown'} at this "
        "run count)."
    )


NOTES_FILE = "robustness-notes.md"


def write(results, sweep, out, figures: bool = True) -> int:
    """Collect RESULTS (if given: a folder or a list of them) into
    OUT's folder/robustness/data.json, then write the page
    and (with ``figures``) the figures from that file; a robustness-notes.md beside OUT is
    appended as the page's last section."""
    out, sweep = Path(out), Path(sweep)
    folder = out.parent / "robustness"
    data_path = folder / "data.json"
    if results is not None:
        folders = _folders(results)
        for i, given in enumerate(folders):
            if not given.is_dir():
                raise ValueError(f"--results {given}: no such folder")
            if given.resolve() in [f.resolve() for f in folders[:i]]:
                raise ValueError(f"--results {given}: given twice")
        if not sweep.is_file():
            raise ValueError(f"--sweep {sweep}: no such file")
        data = collect(folders, sweep)
        if not data["cells"]:
            names = " ".join(map(str, folders))
            raise ValueError(f"--results {names}: no cell of {sweep} has run there")
        folder.mkdir(parents=True, exist_ok=True)
        data_path.write_text(json.dumps(data, indent=1) + "\n")
    if not data_path.exists():
        raise ValueError(f"{data_path}: no data; give --results DIR (a robustness sweep's --out)")
    data = json.loads(data_path.read_text())
    for factor in data["factors"] if figures else []:
        figure(data, factor, folder / figure_name(factor))
    page = build(data, folder.name)
    notes = out.parent / NOTES_FILE
    if notes.is_file():  # the hand-written reading of the committed run, after the numbers
        page += "\n## What these runs show\n\n" + notes.read_text().strip() + "\n"
    out.write_text(page)
    print(f"wrote {out}, {data_path} and {len(data['factors'])} figure(s)")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m goflock_jax.studies.robustness",
                                     description=__doc__.split("\n\n")[0])  # fmt: skip
    parser.add_argument(
        "--results",
        nargs="+",
        default=None,
        metavar="DIR",
        help="the sweep's output folder, or several (their cells merge: e.g. more controllers "
        "or runs flown into a second --out); default: rebuild from the data file",
    )
    parser.add_argument("--sweep", default="sweeps/robustness.toml")
    parser.add_argument("--out", default="docs/robustness.md")  # fmt: skip
    args = parser.parse_args(argv)
    try:
        return write(args.results, args.sweep, args.out)
    except ValueError as err:
        print(f"robustness: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
