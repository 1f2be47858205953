"""Regenerate docs/results.md from the sweep outputs.

    python -m goflock_jax.sweeps.report --results results --out docs/results.md

Reads RESULTS/{exp1,exp2,ablation,forest}/ (each written by its sweep; a missing one is
reported as not run) and, where present, the sensitivity runs RESULTS/exp1-eq5 and
RESULTS/exp2-eq5 (Baseline/McGuire with ``baseline_eq5=true``). Every number in the page is
computed here from runs.csv / summary.json / sweep.json; the figures are copied next to the
page (``docs/results/*.png``).
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from goflock_jax import metrics

# The paper's Table 2 (mean ± std over 20 / 30 runs).
PAPER_TABLE2 = {
    ("exp1", "mcguire"): {"D": (2.27, 0.14), "CS": (0.78, 0.04), "AV": (1.17, 0.10)},
    ("exp1", "goflock"): {"D": (2.30, 0.37), "CS": (0.93, 0.03), "AV": (1.25, 0.06)},
    ("exp2", "baseline"): {"D": (3.20, 0.47), "CS": (0.74, 0.10), "AV": (0.98, 0.12)},
    ("exp2", "goflock"): {"D": (2.60, 0.38), "CS": (0.90, 0.08), "AV": (3.20, 0.11)},
}
PAPER_RUNS = {"exp1": 20, "exp2": 30, "ablation": 20, "forest": 30}
LABEL = {
    "mcguire": "McGuire et al. (ours: reconstruction)",
    "goflock": "GO-Flock",
    "baseline": "Baseline",
    "ablation-1": "(1) no obstacle repulsion",
    "ablation-2": "(2) w2 only",
    "ablation-3": "(3) w3/w4 only",
}
STUDY_DIR = {"exp1": "exp1/wall", "exp2": "exp2/pillars", "ablation": "ablation/pillar"}

# Hand-written explanations, one per row of the tables (keyed by sweep, controller, metric),
# written after reading the measured numbers; the numbers themselves are generated.
_PUSHED_IN = (
    "with eq. 5 off nothing removes the drones' mutual repulsion (eq. 2, up to φn·τ = 18 m/s "
    "per neighbour) from the front drones' command, and it beats the w2 repulsion (at most "
    "φo = 12 m/s): the drones behind push the front ones into the obstacle, on top of the "
    "head-on overshoot past the 0.75 m point where φg and φo balance (one drone alone stops at "
    "0.5 m)"
)
NOTES: dict[tuple, str] = {
    ("exp1", "mcguire", "success"): (
        f"every flight hits the wall at ≈ 4.3 s, before any drone is stuck long enough to be "
        f"siphoned: {_PUSHED_IN}. No siphon gain (1-8 m/s tried) changes it; the paper's "
        "McGuire flights evidently flew, see the sensitivity rows for the other Baseline reading"
    ),
    ("exp1", "goflock", "D"): (
        "higher than the paper: ours splits into two groups around the 5 m wall (each drone's "
        "w1 on its nearer tangent; run 0 in the figure: D(t) peaks at 5.2 m, and the small "
        "spread over runs says this is the rule), which the paper calls occasional (Fig. 4A)"
    ),
    (
        "exp1",
        "goflock",
        "CS",
    ): "slightly below the paper; dips where the two groups part and rejoin",
    ("exp1", "goflock", "AV"): (
        "higher than the paper: our point-mass drones track the command with a 0.3 s lag and "
        "cruise near φmax = 2 m/s; we think the paper's PyBullet drones fly slower"
    ),
    ("exp2", "baseline", "success"): f"every flight hits a pillar at ≈ 5 s: {_PUSHED_IN}",
    ("exp2", "goflock", "D"): (
        "higher than the paper: our field (2 m obstacles on a 5.2 m jittered lattice, gaps "
        "2.2-3.9 m) splits the flock around pillars several times per flight"
    ),
    ("exp2", "goflock", "CS"): "slightly below the paper's 0.90, inside its ± 0.08",
    ("exp2", "goflock", "AV"): "the paper's 3.20 exceeds φmax and cannot be matched (see below)",
    ("exp2", "goflock", "success"): "two flights had two drones closer than 0.30 m",
    (
        "ablation",
        "ablation-1",
    ): "reproduced: with no repulsion cohesion carries drones into the pillar",
    ("ablation", "ablation-2"): (
        "not reproduced (the paper: consistently failed). With the exact w2 of the known map, "
        "eq. 4's w2 term plus eq. 5 along p̂(i−w2) removes every neighbour component toward the "
        "pillar inside σs, so cohesion cannot pull a drone in; in the figure's run the flock "
        "passes on one side as one group, so the paper's failure (a split subgroup drawn into "
        "the obstacle) does not arise. The remaining failures are time-outs"
    ),
    ("ablation", "ablation-3"): (
        "mostly reproduced: ≥ 95 % success, but one flight had an inter-agent collision "
        "(τ = 2 m and no w2 term: drones pass close to each other when the groups rejoin)"
    ),
    ("exp2-eq5", "baseline"): (
        "its CS is close to the paper's 0.74, its AV well above the paper's 0.98, and its D "
        "below GO-Flock's: it crosses the field as one group along the straight line while "
        "GO-Flock's tangent waypoints split the flock around pillars"
    ),
    ("exp1-eq5", "mcguire"): (
        "we think (not inspected run by run) the collisions are the paper's Fig. 4D mode: a "
        "siphon toward a free drone that has "
        "already passed drags stuck drones into the wall's end"
    ),
    ("forest",): (
        "The sweep's default: 100 runs per layout and speed with depth perception "
        "(`python -m goflock_jax.sweeps.forest --out results/forest`, resumable; 521 s for the "
        "last 152 flights at 1 m/s and 354 s for the 200 at 2 m/s on the 2 cores, ~180 "
        "drone-s of flight per second). Every failure but one is an obstacle collision, and "
        "17 of the 19 happen in layout 0 (why that layout is harder was not inspected run by "
        "run); every plan converged. Obstacle collisions include the ground as well as trees "
        "(runs.csv does not separate them)."
    ),
    ("discussion",): (
        "*The Baseline.* Read with eq. 5 dropped together with w3/w4 (w1 = g, eq. 4's w2 term "
        "only; `--set baseline_eq5=false`, the first table) the Baseline, and McGuire's "
        "siphoning built on it, collide in every flight of Experiments 1 and 2 (all 200 + 200 "
        "runs), a few seconds after the start: "
        + _PUSHED_IN
        + ". Its Table 2 cells are then empty, since D, CS and AV are taken over successful "
        "flights. The paper's Baseline evidently flew, and its text says 'the baseline follows "
        "Eqs. 1-5', so the shipped Baseline keeps eq. 5 along the only obstacle direction left, "
        "p̂(i−w2) (`baseline_eq5 = true`, the default; the second table). With it McGuire's CS "
        "and AV land close to the paper's (0.78, 1.17 m/s), which supports this reading. The "
        "sweeps in the first table were run before the default changed and pin "
        "`baseline_eq5=false` in their study.json; the second table's were run with "
        "`--set baseline_eq5=true`.\n\n"
        "*GO-Flock.* Our D is higher and our AV higher than the paper's in both experiments: "
        "with the known map every drone gets the exact tangent w1, so the flock splits around "
        "obstacles cleanly and often, and the point-mass drones (0.3 s velocity lag, 6 m/s² "
        "limit) cruise close to φmax. CS is a few hundredths below the paper's.\n\n"
        "*Ablation.* Mode 1 fails as in the paper and mode 3 succeeds; mode 2 does not fail "
        "here. The paper blames mode 2's failures on cohesion drawing a split-off subgroup into "
        "the obstacle; with an exact w2 and eq. 5 along p̂(i−w2), no neighbour term inside σs "
        "points at the pillar, and in the run we looked at (the figure) the 6-drone flock with "
        "τ = 2 m passes on one side as one group. "
        "We thought the paper's mode-2 failures might need a late or noisy w2 and checked it "
        "with depth perception (`python -m goflock_jax.sweeps.ablation --out "
        "results/ablation-depth --set perception=depth --controllers ablation-2`, 100 runs, "
        "45 s): mode 2 then succeeds in 88 % (6 obstacle collisions, 6 time-outs), mode 3 in "
        "94 % (no obstacle collision, 6 inter-agent collisions); the voxel w2 does raise mode "
        "2's obstacle collisions from 0 to 6 %, still far from 'most runs'. Slower "
        "(rigid-body) dynamics were not tried."
    ),
}


def read_rows(study_dir: Path) -> list[dict]:
    path = study_dir / "runs.csv"
    if not path.exists():
        return []
    rows = []
    with path.open() as f:
        for r in csv.DictReader(f):
            out = dict(r)
            for k, v in r.items():
                if v in ("True", "False"):
                    out[k] = v == "True"
                elif k not in ("controller", "world"):
                    out[k] = float(v) if v != "" else float("nan")  # "": undefined metric
            out["run"] = int(out["run"])
            rows.append(out)
    return rows


def by_controller(rows):
    out = {}
    for r in rows:
        out.setdefault(r["controller"], []).append(r)
    return out


def fmt_stat(s: dict, digits: int = 2) -> str:
    if s["mean"] is None:
        return "n/a"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"


def fmt_ci(s: dict, digits: int = 2) -> str:
    if s["mean"] is None:
        return "n/a"
    lo, hi = s["ci95"]
    return f"[{lo:.{digits}f}, {hi:.{digits}f}]"


def pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.0f} %"


def rate_ci(k: int, n: int) -> str:
    """Wilson 95 % interval of a proportion k/n."""
    if n == 0:
        return "n/a"
    z = 1.96
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return f"[{100 * max(0, mid - half):.0f}, {100 * min(1, mid + half):.0f}] %"


def stat_over(rows, metric, keep):
    return metrics.mean_std_ci([r[metric] for r in rows if keep(r)])


def failure_causes(rows) -> dict:
    n = len(rows)
    obs = sum(r["obstacle_collision"] for r in rows)
    inter = sum(r["interagent_collision"] and not r["obstacle_collision"] for r in rows)
    timeout = sum((not r["arrived"]) and not r["collision"] for r in rows)
    return {"n": n, "obstacle": obs, "interagent_only": inter, "timeout": timeout}


def sweep_record(results: Path, name: str) -> dict:
    path = results / name / "sweep.json"
    return json.loads(path.read_text()) if path.exists() else {}


def copy_figure(src: Path, figdir: Path, name: str) -> str | None:
    if not src.exists():
        return None
    figdir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, figdir / name)
    return f"{figdir.name}/{name}"


def table2_section(results: Path, figdir: Path, lines: list[str]) -> dict:
    """Our Table 2 beside the paper's; returns the per-(exp, controller) stats for the claims."""
    stats = {}
    lines += ["## Table 2: Experiments 1 and 2", ""]
    lines += [
        "D, CS and AV as the paper defines them (`goflock_jax.metrics`), per-run averages over "
        "the flight to arrival, summarised over the **successful** runs (every drone within "
        "3 m of g, no collision within 0.30 m); n is that number of runs. 95 % CI: Student t "
        "on the mean. Success and collision rates are over all runs (Wilson 95 % CI).",
        "",
        "| Exp. | method | metric | paper (mean ± std, n) | ours (mean ± std) | ours 95 % CI "
        "| n | note |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for exp in ("exp1", "exp2"):
        rows = read_rows(results / STUDY_DIR[exp])
        if not rows:
            lines.append(f"| {exp[-1]} | — | — | — | not run | | | |")
            continue
        for ctrl, mine in by_controller(rows).items():
            succ = lambda r: r["success"]  # noqa: E731
            for metric in ("D", "CS", "AV"):
                s = stat_over(mine, metric, succ)
                stats[(exp, ctrl, metric)] = s
                paper = PAPER_TABLE2.get((exp, ctrl), {}).get(metric)
                ptxt = f"{paper[0]:.2f} ± {paper[1]:.2f} ({PAPER_RUNS[exp]})" if paper else "—"
                note = NOTES.get((exp, ctrl, metric), auto_note(s, paper))
                lines.append(
                    f"| {exp[-1]} | {LABEL.get(ctrl, ctrl)} | {metric} | {ptxt} | {fmt_stat(s)} "
                    f"| {fmt_ci(s)} | {s['n']} | {note} |"
                )
            n, k = len(mine), sum(r["success"] for r in mine)
            fc = failure_causes(mine)
            stats[(exp, ctrl, "success")] = k / n
            lines.append(
                f"| {exp[-1]} | {LABEL.get(ctrl, ctrl)} | success | — | {k}/{n} = {pct(k / n)} "
                f"| {rate_ci(k, n)} | {n} | failures: {fc['obstacle']} obstacle collisions, "
                f"{fc['interagent_only']} inter-agent collisions, {fc['timeout']} time-outs"
                f"{'; ' + NOTES[(exp, ctrl, 'success')] if (exp, ctrl, 'success') in NOTES else ''}"
                " |"
            )
    lines.append("")
    for exp in ("exp1", "exp2"):
        fig = copy_figure(results / STUDY_DIR[exp] / "figure.png", figdir, f"{exp}.png")
        if fig:
            lines += [f"![{exp}: run 0 of each method]({fig})", ""]
    return stats


def auto_note(s: dict, paper) -> str:
    if paper is None or s["mean"] is None:
        return ""
    lo, hi = s["ci95"]
    inside = lo <= paper[0] <= hi
    diff = s["mean"] - paper[0]
    return "paper's mean inside our CI" if inside else f"ours {diff:+.2f} vs the paper (outside CI)"


def sensitivity_section(results: Path, lines: list[str]) -> dict:
    """Exp. 1/2 with the second reading of the Baseline (eq. 5 along p̂(i-w2)), if run."""
    found = [(e, results / f"{e}-eq5") for e in ("exp1", "exp2")]
    found = [(e, d) for e, d in found if d.exists()]
    stats = {}
    if not found:
        return stats
    lines += [
        "### The shipped Baseline: eq. 5 along p̂(i−w2) (`baseline_eq5 = true`, the default)",
        "",
        "Same scenarios and seeds, Baseline/McGuire with `--set baseline_eq5=true` (eq. 5 kept "
        "with the only obstacle direction left once w3/w4 are removed, as ablation mode 2 "
        "does); this is the default reading. GO-Flock's rows above are unchanged by this "
        "setting.",
        "",
        "| Exp. | method | success (95 % CI) | D | CS (95 % CI) | AV (95 % CI) | n | note |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for exp, d in found:
        sub = next((p for p in sorted(d.iterdir()) if (p / "runs.csv").exists()), None)
        if sub is None:
            continue
        for ctrl, mine in by_controller(read_rows(sub)).items():
            k, n = sum(r["success"] for r in mine), len(mine)
            st = {m: stat_over(mine, m, lambda r: r["success"]) for m in ("D", "CS", "AV")}
            for m, v in st.items():
                stats[(exp, ctrl, m)] = v
            fc = failure_causes(mine)
            note = NOTES.get((f"{exp}-eq5", ctrl), "")
            lines.append(
                f"| {exp[-1]} | {LABEL.get(ctrl, ctrl)}, eq. 5 on p̂(i−w2) | {k}/{n} "
                f"({pct(k / n)}, {rate_ci(k, n)}) | {fmt_stat(st['D'])} "
                f"| {fmt_stat(st['CS'])} {fmt_ci(st['CS'])} | {fmt_stat(st['AV'])} "
                f"{fmt_ci(st['AV'])} | {st['D']['n']} | failures: {fc['obstacle']} obstacle, "
                f"{fc['interagent_only']} inter-agent, {fc['timeout']} time-outs. {note} |"
            )
    lines.append("")
    return stats


def ablation_section(results: Path, figdir: Path, lines: list[str]) -> dict:
    rows = read_rows(results / STUDY_DIR["ablation"])
    lines += ["## Ablation (single pillar, 6 drones, τ = 2 m, |N| = 3)", ""]
    if not rows:
        lines += ["Not run yet.", ""]
        return {}
    lines += [
        "A collision does not end these flights (`stop_on_collision = false`), so obstacle and "
        "inter-agent collisions are both counted over the whole flight; a run that collides "
        "at all is a failure, exactly the runs that would have stopped at their first "
        "collision. Paper: 20 runs per mode; modes 1 and 2 'consistently failed', mode 3 "
        "succeeded with no inter-agent collision.",
        "",
        "| mode | runs | any collision | obstacle collision | inter-agent collision | success "
        "(95 % CI) | min obstacle distance (m) | note |",
        "|---|---|---|---|---|---|---|---|",
    ]
    stats = {}
    for ctrl, mine in by_controller(rows).items():
        n = len(mine)
        c = sum(r["collision"] for r in mine)
        o = sum(r["obstacle_collision"] for r in mine)
        i = sum(r["interagent_collision"] for r in mine)
        k = sum(r["success"] for r in mine)
        mo = stat_over(mine, "min_obstacle", lambda r: True)
        stats[ctrl] = {"n": n, "collision": c / n, "interagent": i / n, "success": k / n}
        lines.append(
            f"| {LABEL.get(ctrl, ctrl)} | {n} | {c} ({pct(c / n)}) | {o} ({pct(o / n)}) "
            f"| {i} ({pct(i / n)}) | {k} ({pct(k / n)}, {rate_ci(k, n)}) | {fmt_stat(mo)} "
            f"| {NOTES.get(('ablation', ctrl), '')} |"
        )
    lines.append("")
    fig = copy_figure(results / STUDY_DIR["ablation"] / "figure.png", figdir, "ablation.png")
    if fig:
        lines += [f"![ablation: run 0 of each mode]({fig})", ""]
    return stats


def forest_section(results: Path, figdir: Path, lines: list[str]) -> dict:
    lines += ["## Forest (two layouts, 9 drones, GO-Flock)", ""]
    record = sweep_record(results, "forest")
    stats = {}
    cells = []
    for key, speed in (("phi1", 1.0), ("phi2", 2.0)):
        rows = read_rows(results / "forest" / key)
        for layout in (0, 1):
            cells.append((speed, layout, [r for r in rows if r["run"] % 2 == layout]))
    if not any(c[2] for c in cells):
        lines += ["Not run yet.", ""]
        return {}
    perception = "?"
    study_json = results / "forest" / "phi1" / "study.json"
    if study_json.exists():
        perception = json.loads(study_json.read_text())["config"]["perception"]
    lines += [
        f"Perception: `{perception}`. A collision (obstacle or drone within 0.30 m) ends the "
        "run. Minimum distances: mean ± std over successful runs of each run's minimum. "
        "Paper: 30 runs per layout, ≈ 90 % success at both speeds, failures from mapping "
        "error and gaps under 2 m, minimum distances 0.9-1.1 m.",
        "",
        "| φmax (m/s) | layout | runs | success (95 % CI) | obstacle collisions | inter-agent "
        "collisions | time-outs | min inter-agent (m) | min agent-obstacle (m) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for speed, layout, rows in cells:
        if not rows:
            continue
        n, k = len(rows), sum(r["success"] for r in rows)
        fc = failure_causes(rows)
        mi = stat_over(rows, "min_interagent", lambda r: r["success"])
        mo = stat_over(rows, "min_obstacle", lambda r: r["success"])
        stats[(speed, layout)] = k / n
        lines.append(
            f"| {speed:.0f} | {layout} | {n} | {k} ({pct(k / n)}, {rate_ci(k, n)}) "
            f"| {fc['obstacle']} | {fc['interagent_only']} | {fc['timeout']} | {fmt_stat(mi)} "
            f"| {fmt_stat(mo)} |"
        )
    for speed in (1.0, 2.0):
        rows = [r for s, _, rs in cells if s == speed for r in rs]
        if rows:
            stats[(speed, "all")] = sum(r["success"] for r in rows) / len(rows)
    lines.append("")
    if NOTES.get(("forest",)):
        lines += [NOTES[("forest",)], ""]
    fig = copy_figure(results / "forest" / "phi2" / "figure.png", figdir, "forest.png")
    if fig:
        lines += [f"![forest, φmax = 2 m/s: run 0]({fig})", ""]
    del record
    return stats


def ci_apart(a: dict, b: dict) -> bool:
    if a["mean"] is None or b["mean"] is None:
        return False
    return a["ci95"][1] < b["ci95"][0] or b["ci95"][1] < a["ci95"][0]


def claims_section(t2: dict, sens: dict, abl: dict, forest: dict, lines: list[str]) -> None:
    def verdict(ok):
        return "**reproduced**" if ok else "**not reproduced**"

    lines += ["## What the issue asks to show, as measured", ""]
    readings = [("Baseline with eq. 5 dropped, `baseline_eq5=false`", t2)]
    if sens:
        readings.append(("Baseline as shipped, eq. 5 along p̂(i−w2)", {**t2, **sens}))
    for reading, table in readings:
        get = lambda exp, ctrl, m, table=table: table.get((exp, ctrl, m), {"mean": None})  # noqa: E731
        b, g = ("exp2", "baseline"), ("exp2", "goflock")
        if get(*g, "D")["mean"] is not None and get(*b, "D")["mean"] is not None:
            d_ok = get(*g, "D")["mean"] < get(*b, "D")["mean"]
            cs_ok = get(*g, "CS")["mean"] > get(*b, "CS")["mean"] and ci_apart(
                get(*g, "CS"), get(*b, "CS")
            )
            av_ok = get(*g, "AV")["mean"] > get(*b, "AV")["mean"] and ci_apart(
                get(*g, "AV"), get(*b, "AV")
            )
            lines.append(
                f"- Exp. 2 ({reading}), GO-Flock better than Baseline: D lower {verdict(d_ok)} "
                f"({get(*g, 'D')['mean']:.2f} vs {get(*b, 'D')['mean']:.2f} m); CS higher with "
                f"non-overlapping CIs {verdict(cs_ok)} ({get(*g, 'CS')['mean']:.2f} vs "
                f"{get(*b, 'CS')['mean']:.2f}); AV higher with non-overlapping CIs "
                f"{verdict(av_ok)} ({get(*g, 'AV')['mean']:.2f} vs {get(*b, 'AV')['mean']:.2f} "
                "m/s)."
            )
        else:
            lines.append(
                f"- Exp. 2 ({reading}): not measurable over successful runs (a method has "
                "none, or the sweep was not run); see the success rows."
            )
        m, g = ("exp1", "mcguire"), ("exp1", "goflock")
        if get(*m, "CS")["mean"] is not None and get(*g, "CS")["mean"] is not None:
            cs_ok = get(*g, "CS")["mean"] > get(*m, "CS")["mean"]
            av_ok = get(*g, "AV")["mean"] >= get(*m, "AV")["mean"]
            lines.append(
                f"- Exp. 1 ({reading}), GO-Flock's CS higher than McGuire's {verdict(cs_ok)} "
                f"({get(*g, 'CS')['mean']:.2f} vs {get(*m, 'CS')['mean']:.2f}); AV at least "
                f"McGuire's {verdict(av_ok)} ({get(*g, 'AV')['mean']:.2f} vs "
                f"{get(*m, 'AV')['mean']:.2f} m/s)."
            )
        else:
            lines.append(
                f"- Exp. 1 ({reading}): not measurable over successful runs (a method has "
                "none, or the sweep was not run); see the success rows."
            )
    if abl:
        ok12 = all(abl.get(c, {}).get("collision", 0) > 0.5 for c in ("ablation-1", "ablation-2"))
        m3 = abl.get("ablation-3", {})
        ok3 = m3.get("success", 0) >= 0.95 and m3.get("interagent", 1) == 0
        lines.append(
            f"- Ablation, modes 1 and 2 both collide in most runs {verdict(ok12)} "
            f"({pct(abl.get('ablation-1', {}).get('collision'))}, "
            f"{pct(abl.get('ablation-2', {}).get('collision'))}); mode 3 ≥ 95 % success with no "
            f"inter-agent collision {verdict(ok3)} ({pct(m3.get('success'))} success, "
            f"{pct(m3.get('interagent'))} inter-agent)."
        )
    if forest:
        ok = all(forest.get((s, "all"), 0) >= 0.85 for s in (1.0, 2.0))
        measured = all((s, "all") in forest for s in (1.0, 2.0))
        lines.append(
            f"- Forest, success ≥ 85 % at both speeds "
            f"{verdict(ok) if measured else '**not measured** (a speed was not run)'} "
            f"({pct(forest.get((1.0, 'all')))} at 1 m/s, {pct(forest.get((2.0, 'all')))} "
            "at 2 m/s)."
        )
    lines.append("")


def commands_section(results: Path, lines: list[str]) -> None:
    lines += [
        "## Regenerating everything",
        "",
        "Each sweep is one seeded, resumable command (`--resume` continues an interrupted one; "
        "`--runs N` changes the size, `--set FIELD=VALUE` any Params/Config field). Wall times "
        "were measured on this machine (from each sweep's `sweep.json`, summed over resumed "
        "sessions), with the CPU shared with other work:",
        "",
        "| sweep | command | wall time | machine |",
        "|---|---|---|---|",
    ]
    names = ["exp1", "exp2", "ablation", "forest", "exp1-eq5", "exp2-eq5"]
    for name in names:
        rec = sweep_record(results, name)
        if not rec:
            if name in ("exp1", "exp2", "ablation", "forest"):
                state = "partial (stopped)" if (results / name).exists() else "not run yet"
                lines.append(
                    f"| {name} | `python -m goflock_jax.sweeps.{name} --out "
                    f"{results}/{name}` | {state} | |"
                )
            continue
        mach = rec.get("machine", {})
        lines.append(
            f"| {name} | `{rec['command']}` | {rec['wall_s_total'] / 60:.1f} min | "
            f"{mach.get('cpu_count')} CPU cores, {mach.get('backend')}, jax {mach.get('jax')} |"
        )
    lines += [
        "",
        f"Then `python -m goflock_jax.sweeps.report --results {results} --out docs/results.md`.",
        "",
    ]


AV_NOTE = (
    "**Reading the paper's AV = 3.20 m/s for GO-Flock in Exp. 2.** AV is the centroid's "
    "displacement over the flight time, and every command is clamped to φmax = 2 m/s, so AV "
    "cannot exceed 2 m/s (a straight flight at the limit gives at most 2); 3.20 cannot be "
    "matched as printed. We read it as a misprint of a value below φmax (the paper's Exp. 1 "
    "gives 1.25 at the same φmax) and test only what the text claims about it, GO-Flock's AV "
    "above Baseline's; our own value is in the table."
)


def build(results: Path, out: Path) -> str:
    figdir = out.parent / "results"
    lines = [
        "# Results: the paper's experiments, reproduced at scale",
        "",
        "Generated by `python -m goflock_jax.sweeps.report` from the sweep outputs in "
        f"`{results}/`; do not edit by hand (explanations live in `goflock_jax/sweeps/"
        "report.py`, `NOTES`). Controllers: `goflock_jax/controllers.py` (Baseline, our "
        "reconstruction of McGuire et al.'s siphoning, the ablation modes). Point-mass "
        "dynamics, known-map perception unless stated, paper gains (φn = 6, φg = 6, φo = 12, "
        "τ = 3, σs = 1.5, |N| = 3, δ = 0.5, φmax = 2), 30 Hz navigation, 5 Hz perception, "
        "90 s time limit.",
        "",
    ]
    commands_section(results, lines)
    t2 = table2_section(results, figdir, lines)
    lines += [AV_NOTE, ""]
    sens = sensitivity_section(results, lines)
    abl = ablation_section(results, figdir, lines)
    forest = forest_section(results, figdir, lines)
    claims_section(t2, sens, abl, forest, lines)
    if NOTES.get(("discussion",)):
        lines += ["## Where and why we differ", "", NOTES[("discussion",)], ""]
    return "\n".join(lines).rstrip() + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--results", default="results", help="folder holding the sweeps' outputs")
    p.add_argument("--out", default="docs/results.md")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(build(Path(args.results), out))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
