"""Regenerate docs/results.md from the committed small summary files under docs/results/data/.

    goflock report [--results RESULTS] [--data docs/results/data] [--sweeps sweeps]
        [--notes docs/results-notes.md] [--out docs/results.md]

Which cell of which sweep feeds which part of the page is read from the sweep files
(``report = "EXPERIMENT:VARIANT"``, ``figure``, ``same_as``; see docs/sweeps.md). With
``--results`` the sweep outputs in RESULTS/<sweep>/ are first collected into DATA (`collect`):
per study its study.json, a summary.json recomputed from its runs.csv (so an unfinished study
counts the runs it has), for the forest a per-layout summary (layouts.json), and each sweep's
sweep.json; the cells with a ``figure`` have their figure copied to docs/results/FIGURE.png.
The page is then built from DATA alone (`build`): every number in it is computed here from
those files, never typed in. The explanations are hand-written in NOTES (docs/results-notes.md);
the page includes its sections where they belong.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
from scipy import stats

from goflock_jax import metrics
from goflock_jax.experiment import read_runs
from goflock_jax.studies.sweep import report_index

# The paper's Table 2 (mean ± std over 20 / 30 runs).
PAPER_TABLE2 = {
    ("exp1", "mcguire"): {"D": (2.27, 0.14), "CS": (0.78, 0.04), "AV": (1.17, 0.10)},
    ("exp1", "goflock"): {"D": (2.30, 0.37), "CS": (0.93, 0.03), "AV": (1.25, 0.06)},
    ("exp2", "baseline"): {"D": (3.20, 0.47), "CS": (0.74, 0.10), "AV": (0.98, 0.12)},
    ("exp2", "goflock"): {"D": (2.60, 0.38), "CS": (0.90, 0.08), "AV": (3.20, 0.11)},
}
PAPER_RUNS = {"exp1": 20, "exp2": 30, "ablation": 20, "forest": 30}
LABEL = {
    "mcguire": "McGuire et al. (our reconstruction)",
    "goflock": "GO-Flock",
    "baseline": "Baseline",
    "ablation-1": "(1) no obstacle repulsion",
    "ablation-2": "(2) w2 only",
    "ablation-3": "(3) w3/w4 only",
}
# Similarity margin of "similar dispersion" (Exp. 1): the 95 % CI of GO-Flock's mean D minus
# McGuire's must lie within ±10 % of McGuire's mean D.
SIMILAR_MARGIN = 0.10

# The hand-written sections of NOTES (docs/results-notes.md) the page includes, by their
# "## " heading, and where: after the introduction, after Table 2, at the end.
NOTE_STATUS = "State of this page"
NOTE_AV = "Reading the paper's AV = 3.20 m/s for GO-Flock in Exp. 2"
NOTE_DISCUSSION = "Where and why we differ"
# The order of the sweeps on the page (any other sweep file follows, by name).
PAGE_ORDER = ("exp1", "exp2", "ablation", "forest", "readings")
# The order of the experiments in the readings table's run counts.
EXPERIMENTS = ("exp2", "ablation", "exp1")


@dataclasses.dataclass(frozen=True)
class Source:
    """Where the page's numbers come from: DATA (the collected summaries) and the sweep files'
    index (`sweep.report_index`: which cell feeds which entry)."""

    data: Path
    index: dict

    @property
    def sweeps(self) -> dict[str, int]:
        """{sweep name: target runs per cell}, in PAGE_ORDER, then any other by name."""
        return sweep_order(self.index)

    def readings(self) -> list[str]:
        """The readings study's variants, in its file's order."""
        seen = []
        for role, entry in self.index.items():
            if not role.startswith("_") and entry["sweep"] == "readings":
                variant = role.split(":", 1)[1]
                if variant not in seen:
                    seen.append(variant)
        return seen


def sweep_order(index: dict) -> dict[str, int]:
    """The index's {sweep name: target runs per cell} in PAGE_ORDER, then the others by name."""
    rank = {name: i for i, name in enumerate(PAGE_ORDER)}
    names = sorted(index["_sweeps"], key=lambda n: (rank.get(n, len(rank)), n))
    return {n: index["_sweeps"][n] for n in names}


def read_notes(path: Path) -> dict[str, str]:
    """{"## " heading: its text} of the hand-written notes page (empty if there is none)."""
    if not path.exists():
        return {}
    notes, heading = {}, None
    for line in path.read_text().splitlines():
        if line.startswith("## "):
            heading = line[3:].strip()
            notes[heading] = []
        elif heading is not None:
            notes[heading].append(line)
    # one line per paragraph, as the generated text (the notes are wrapped for editing)
    return {
        k: "\n\n".join(" ".join(par.split("\n")) for par in "\n".join(v).strip().split("\n\n"))
        for k, v in notes.items()
    }


# --------------------------------------------------------------------------------------------
# Collecting the sweep outputs into small committed files
# --------------------------------------------------------------------------------------------


def _study_dirs(root: Path):
    return sorted(p.parent for p in root.rglob("study.json"))


def collect(results: Path, data: Path, figures: Path, index: dict) -> list[str]:
    """Summaries of every study under RESULTS into DATA; returns the studies collected."""
    found = []
    for sweep in sweep_order(index):
        src = results / sweep
        if not src.is_dir():
            continue
        dst = data / sweep
        dst.mkdir(parents=True, exist_ok=True)
        if (src / "sweep.json").exists():
            shutil.copyfile(src / "sweep.json", dst / "sweep.json")
        for study in _study_dirs(src):
            rel = study.relative_to(src)
            out = dst / rel
            out.mkdir(parents=True, exist_ok=True)
            description = json.loads((study / "study.json").read_text())
            cols = read_runs(study / "runs.csv")
            summary = {c: _summary(cols, c) for c in description["controllers"]}
            (out / "study.json").write_text(json.dumps(description, indent=2) + "\n")
            (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            if sweep == "forest":
                layouts = {
                    str(layout): {
                        c: _summary(cols, c, lambda cl, layout=layout: cl["run"] % 2 == layout)
                        for c in description["controllers"]
                    }
                    for layout in (0, 1)
                }
                (out / "layouts.json").write_text(json.dumps(layouts, indent=2) + "\n")
            found.append(f"{sweep}/{rel}")
    figures.mkdir(parents=True, exist_ok=True)
    for entry in index.get("_figures", []):
        fig = results / entry["sweep"] / entry["cell"] / "figure.png"
        if fig.exists():
            shutil.copyfile(fig, figures / f"{entry['figure']}.png")
    return found


def _summary(cols: dict, controller: str, keep=None) -> dict:
    if not cols:
        return metrics.summarise({})
    mask = cols["controller"] == controller
    if keep is not None:
        mask &= keep(cols)
    return metrics.summarise({k: v[mask] for k, v in cols.items()})


# --------------------------------------------------------------------------------------------
# Reading the data
# --------------------------------------------------------------------------------------------


def load(src: Source, sweep: str, study: str) -> dict | None:
    """{controller: summary} of DATA/<sweep>/<study>/, with "_config" its Config; or None."""
    d = src.data / sweep / study
    if not (d / "summary.json").exists():
        return None
    summary = json.loads((d / "summary.json").read_text())
    if not any(s.get("n_runs") for s in summary.values()):
        return None
    study = json.loads((d / "study.json").read_text())
    summary["_config"], summary["_config_params"] = study["config"], study["params"]
    return summary


def sweep_record(src: Source, sweep: str) -> dict:
    path = src.data / sweep / "sweep.json"
    return json.loads(path.read_text()) if path.exists() else {}


def cell(src: Source, experiment: str, variant: str) -> dict | None:
    """The summaries of one experiment under a variant: "reported" (the main sweep's depth
    study), "known" (its known-map study) or a readings name; the sweep files' ``report =
    "EXPERIMENT:VARIANT"`` says which cell that is. A cell that has not run is read from its
    ``same_as`` (an identical study of another sweep) if that has."""
    entry = src.index.get(f"{experiment}:{variant}")
    if entry is None:
        return None
    found = load(src, entry["sweep"], entry["cell"])
    if found is None and entry["same_as"]:
        sweep, _, key = entry["same_as"].partition("/")
        found = load(src, sweep, key)
    return found


# --------------------------------------------------------------------------------------------
# Statistics and formatting
# --------------------------------------------------------------------------------------------


def fmt_stat(s: dict | None, digits: int = 2) -> str:
    if not s or s["mean"] is None:
        return "n/a"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"


def fmt_ci(s: dict | None, digits: int = 2) -> str:
    if not s or s["mean"] is None:
        return "n/a"
    lo, hi = s["ci95"]
    return f"[{lo:.{digits}f}, {hi:.{digits}f}]"


def pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.0f} %"


def wilson(k: int, n: int) -> tuple[float, float]:
    """Wilson 95 % interval of a proportion k/n."""
    z = 1.96
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def rate_text(rate, n: int) -> str:
    if rate is None or not n:
        return "n/a"
    k = int(round(rate * n))
    lo, hi = wilson(k, n)
    return f"{k}/{n} ({100 * rate:.0f} %, [{100 * lo:.0f}, {100 * hi:.0f}] %)"


def welch(a: dict, b: dict) -> tuple[float, float, float] | None:
    """Mean of a minus mean of b with its Welch 95 % CI, from {mean, std, n} summaries."""
    if not a or not b or a["mean"] is None or b["mean"] is None or min(a["n"], b["n"]) < 2:
        return None
    va, vb = a["std"] ** 2 / a["n"], b["std"] ** 2 / b["n"]
    diff = a["mean"] - b["mean"]
    se = np.sqrt(va + vb)
    if se == 0:
        return diff, diff, diff
    dof = (va + vb) ** 2 / (va**2 / (a["n"] - 1) + vb**2 / (b["n"] - 1))
    half = float(stats.t.ppf(0.975, dof) * se)
    return diff, diff - half, diff + half


# --------------------------------------------------------------------------------------------
# The paper's claims, each a test on one cell (all-runs figures: the paper averages every run)
# --------------------------------------------------------------------------------------------


def _metric(c: dict, controller: str, metric: str, over: str):
    s = c.get(controller)
    if not s or not s.get("n_runs"):
        return None
    return s["all_runs"][metric] if over == "all" else s[metric]


def _compare(c, metric, ours, theirs, sign, over):
    """GO-Flock better than the other method: the difference's CI on the claimed side of 0."""
    d = welch(_metric(c, ours, metric, over), _metric(c, theirs, metric, over))
    if d is None:
        return None, "n/a"
    ok = d[2] < 0 if sign < 0 else d[1] > 0
    return ok, f"{d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}]"


def _similar(c, over):
    a, b = _metric(c, "goflock", "D", over), _metric(c, "mcguire", "D", over)
    d = welch(a, b)
    if d is None:
        return None, "n/a"
    margin = SIMILAR_MARGIN * b["mean"]
    return (-margin <= d[1] and d[2] <= margin), f"{d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}]"


def _modes_fail(c, over):
    rates = [1 - c[m]["success_rate"] for m in ("ablation-1", "ablation-2") if c.get(m)]
    if len(rates) < 2 or any(r is None for r in rates):
        return None, "n/a"
    n = [c[m]["n_runs"] for m in ("ablation-1", "ablation-2")]
    return all(r > 0.5 for r in rates), (
        f"fail {pct(rates[0])} / {pct(rates[1])} (n {n[0]} / {n[1]})"
    )


def _mode3_succeeds(c, over):
    s = c.get("ablation-3")
    if not s or not s.get("n_runs"):
        return None, "n/a"
    ok = s["success_rate"] >= 0.95 and s["interagent_collision_rate"] == 0
    return ok, (
        f"success {pct(s['success_rate'])}, inter-agent {pct(s['interagent_collision_rate'])} "
        f"(n {s['n_runs']})"
    )


# (key, experiment, claim text, test(cell, over) -> (verdict | None, numbers))
CLAIMS = [
    ("exp1-D", "exp1", "Exp. 1: D similar, GO-Flock vs McGuire (2.30 vs 2.27 m)", _similar),
    ("exp1-CS", "exp1", "Exp. 1: CS higher for GO-Flock (0.93 vs 0.78)",
     lambda c, o: _compare(c, "CS", "goflock", "mcguire", +1, o)),
    ("exp1-AV", "exp1", "Exp. 1: AV higher for GO-Flock (1.25 vs 1.17 m/s)",
     lambda c, o: _compare(c, "AV", "goflock", "mcguire", +1, o)),
    ("exp2-D", "exp2", "Exp. 2: D lower for GO-Flock (2.60 vs 3.20 m)",
     lambda c, o: _compare(c, "D", "goflock", "baseline", -1, o)),
    ("exp2-CS", "exp2", "Exp. 2: CS higher for GO-Flock (0.90 vs 0.74)",
     lambda c, o: _compare(c, "CS", "goflock", "baseline", +1, o)),
    ("exp2-AV", "exp2", "Exp. 2: AV higher for GO-Flock (3.20 vs 0.98 m/s)",
     lambda c, o: _compare(c, "AV", "goflock", "baseline", +1, o)),
    ("abl-12", "ablation", "Ablation: modes 1 and 2 fail in most runs", _modes_fail),
    ("abl-3", "ablation", "Ablation: mode 3 ≥ 95 % success, no inter-agent collision",
     _mode3_succeeds),
]  # fmt: skip
CLAIM_RULES = (
    "A comparison claim is reproduced when the Welch 95 % CI of GO-Flock's mean minus the "
    "other method's lies entirely on the claimed side of 0 (shown: difference [CI]); "
    f"'similar D' when that CI lies within ±{SIMILAR_MARGIN:.0%} of McGuire's mean D; the "
    "ablation's 'consistently failed' when modes 1 and 2 each fail (collide or never arrive) "
    "in more than half of their runs, and mode 3's claim when it succeeds in ≥ 95 % with no "
    "inter-agent collision. Exp. 1/2 claims use D, CS and AV over **all runs** (the paper "
    "averages every run). The rules were fixed before the runs."
)


def verdict(ok) -> str:
    return "not run" if ok is None else ("**yes**" if ok else "**no**")


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------


def _config_text(cfg: dict) -> str:
    return f"{cfg['perception']}, {cfg['collision_response']}"


def runs_section(src: Source, lines: list[str]) -> None:
    lines += [
        "## What was run (every cell and its run count)",
        "",
        "Target run counts (each sweep file's `runs`): Exp. 1 and 2 200 per method, the "
        "ablation 100 per mode, each readings cell 100, the forest 100 per layout and speed "
        "(200 per study). A study below its target is one still running or stopped; `--resume` "
        "completes it.",
        "",
        "| sweep | study | perception, collision response | runs per controller | target |",
        "|---|---|---|---|---|",
    ]
    any_found = False
    for sweep, target in src.sweeps.items():
        root = src.data / sweep
        if not root.is_dir():
            continue
        for study in _study_dirs(root):
            summary = json.loads((study / "summary.json").read_text())
            cfg = json.loads((study / "study.json").read_text())["config"]
            counts = ", ".join(f"{c} {s['n_runs']}" for c, s in summary.items())
            done = all(x["n_runs"] >= target for x in summary.values())
            lines.append(
                f"| {sweep} | {study.relative_to(root)} | {_config_text(cfg)} | {counts} "
                f"| {target}{'' if done else ' (not reached)'} |"
            )
            any_found = True
    if not any_found:
        lines.append("| — | nothing collected yet | | | |")
    lines.append("")


def table2_section(src: Source, lines: list[str]) -> None:
    rep = setting(src, "reported", "depth + contact")
    pas = setting(src, "collision_response-pass", "depth + pass")
    known = setting(src, "known", "known + contact")
    lines += [
        "## Table 2: Experiments 1 and 2",
        "",
        "Headline: **depth perception, collision_response = contact, D/CS/AV over all runs** "
        "(the paper's flights used each drone's depth map, went on after a collision in "
        "PyBullet, and its Table 2 averages every run). We take contact rather than pass as "
        "the headline because a drone that meets an obstacle in a physics engine is stopped "
        "by it, not carried through; pass (from the readings sweep) is beside it. Per-run D "
        "and CS are averaged over the flight up to arrival (or the time limit); mean ± std "
        "over runs, 95 % CI Student t. Successful-only figures (arrived, no collision within "
        "0.30 m) and the known map (perfect perception, contact) are given for reference.",
        "",
        f"| Exp. | method | metric | paper (mean ± std, n) | **{rep}, all runs** (95 % CI) n "
        f"| {rep}, successful runs, n | {pas}, all runs, n | {known}, all runs, n |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for exp in ("exp1", "exp2"):
        rep = cell(src, exp, "reported")
        pas = cell(src, exp, "collision_response-pass")
        known = cell(src, exp, "known")
        if rep is None:
            lines.append(f"| {exp[-1]} | — | — | — | not run yet | | | |")
            continue
        for ctrl in (c for c in rep if not c.startswith("_")):
            for metric in ("D", "CS", "AV"):
                paper = PAPER_TABLE2.get((exp, ctrl), {}).get(metric)
                ptxt = f"{paper[0]:.2f} ± {paper[1]:.2f} ({PAPER_RUNS[exp]})" if paper else "—"
                a = rep[ctrl]["all_runs"][metric]
                others = []
                for c in (pas, known):
                    s = c.get(ctrl) if c else None
                    others.append(
                        f"{fmt_stat(s['all_runs'][metric])}, {s['all_runs'][metric]['n']}"
                        if s and s.get("n_runs") else "not run"
                    )  # fmt: skip
                lines.append(
                    f"| {exp[-1]} | {LABEL.get(ctrl, ctrl)} | {metric} | {ptxt} "
                    f"| **{fmt_stat(a)}** {fmt_ci(a)} {a['n']} "
                    f"| {fmt_stat(rep[ctrl][metric])}, {rep[ctrl][metric]['n']} "
                    f"| {others[0]} | {others[1]} |"
                )
            cells = []
            for c in (rep, pas, known):
                s = c.get(ctrl) if c else None
                cells.append(_outcome(s) if s and s.get("n_runs") else "not run")
            lines.append(
                f"| {exp[-1]} | {LABEL.get(ctrl, ctrl)} | outcome | — | {cells[0]} | "
                f"| {cells[1]} | {cells[2]} |"
            )
    lines.append("")
    for exp in ("exp1", "exp2"):
        if (src.data.parent / f"{exp}.png").exists():
            lines += [f"![{exp}: run 0 of each method, reported setting](results/{exp}.png)", ""]


def _outcome(s: dict) -> str:
    n = s["n_runs"]
    return (
        f"success {rate_text(s['success_rate'], n)}; runs with an obstacle collision "
        f"{pct(s['obstacle_collision_rate'])}, inter-agent {pct(s['interagent_collision_rate'])}"
        f"; arrived {pct(s.get('arrival_rate'))}"
    )


def ablation_section(src: Source, lines: list[str]) -> None:
    lines += ["## Ablation (single pillar, 6 drones, τ = 2 m, |N| = 3)", ""]
    reported = f"{setting(src, 'reported', 'depth + contact')} (reported)"
    known = setting(src, "known", "known + contact")
    rows = [
        (reported, cell(src, "ablation", "reported")),
        (known, cell(src, "ablation", "known")),
    ]
    if all(c is None for _, c in rows):
        lines += ["Not run yet.", ""]
        return
    lines += [
        "Flights go on after a collision (contact), so obstacle and inter-agent collisions are "
        "both counted over the whole flight; a run that collides at all, or never arrives, is "
        "a failure. Paper: 20 runs per mode; modes 1 and 2 'consistently failed', mode 3 "
        "succeeded with no inter-agent collision.",
        "",
        "| perception | mode | runs | success (95 % CI) | obstacle collision | inter-agent "
        "collision | time-out | min agent-obstacle (m) | min inter-agent (m) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, c in rows:
        if c is None:
            lines.append(f"| {label} | — | not run yet | | | | | | |")
            continue
        for ctrl in (k for k in c if not k.startswith("_")):
            s = c[ctrl]
            if not s.get("n_runs"):
                continue
            lines.append(
                f"| {label} | {LABEL.get(ctrl, ctrl)} | {s['n_runs']} "
                f"| {rate_text(s['success_rate'], s['n_runs'])} "
                f"| {pct(s['obstacle_collision_rate'])} | {pct(s['interagent_collision_rate'])} "
                f"| {pct(s.get('timeout_rate'))} | {fmt_stat(s['min_obstacle'])} "
                f"| {fmt_stat(s['min_interagent'])} |"
            )
    lines.append("")
    if (src.data.parent / "ablation.png").exists():
        lines += ["![ablation: run 0 of each mode, reported setting](results/ablation.png)", ""]


def forest_section(src: Source, lines: list[str]) -> dict:
    lines += ["## Forest (two layouts, 9 drones, GO-Flock)", ""]
    found = {}
    for role in ("forest:phi1", "forest:phi2"):
        entry = src.index.get(role)
        path = src.data / entry["sweep"] / entry["cell"] / "layouts.json" if entry else None
        if path is not None and path.exists():
            whole = load(src, entry["sweep"], entry["cell"])
            if whole is None:
                continue
            found[float(whole["_config_params"]["phi_max"])] = (json.loads(path.read_text()), whole)
    if not found:
        lines += ["Not re-run with this version yet.", ""]
        return {}
    cfg = next(iter(found.values()))[1]["_config"]
    lines += [
        f"Perception `{cfg['perception']}`; a collision (obstacle or drone within 0.30 m) ends "
        "the run as a failure, the paper's definition. Minimum distances: mean ± std over "
        "every run of each run's minimum. Paper: 30 runs per layout, ≈ 90 % success at both "
        "speeds, minimum distances 0.9-1.1 m.",
        "",
        "| φmax (m/s) | layout | runs | success (95 % CI) | obstacle collision | inter-agent "
        "collision | time-out | min inter-agent (m) | min agent-obstacle (m) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    out = {}
    for speed, (layouts, whole) in found.items():
        for layout, summary in layouts.items():
            s = summary["goflock"]
            if not s.get("n_runs"):
                continue
            lines.append(
                f"| {speed:.0f} | {layout} | {s['n_runs']} | "
                f"{rate_text(s['success_rate'], s['n_runs'])} "
                f"| {pct(s['obstacle_collision_rate'])} | {pct(s['interagent_collision_rate'])} "
                f"| {pct(s.get('timeout_rate'))} | {fmt_stat(s['min_interagent'])} "
                f"| {fmt_stat(s['min_obstacle'])} |"
            )
        out[speed] = whole["goflock"]
    lines.append("")
    if (src.data.parent / "forest.png").exists():
        lines += ["![forest, φmax = 2 m/s: run 0](results/forest.png)", ""]
    return out


def setting(src: Source, variant: str, default: str) -> str:
    """ "perception + collision response" as the variant's studies ran (the first found)."""
    for exp in ("exp2", "exp1", "ablation"):
        c = cell(src, exp, variant)
        if c:
            return _config_text(c["_config"]).replace(", ", " + ")
    return default


def claims_section(src: Source, forest: dict, lines: list[str]) -> None:
    lines += ["## The paper's claims, as measured", "", CLAIM_RULES, ""]
    rep = setting(src, "reported", "depth + contact")
    known = setting(src, "known", "known + contact")
    lines += [
        f"| claim | {rep}, all runs (headline) | {rep}, successful runs | {known}, all runs |",
        "|---|---|---|---|",
    ]
    for _key, exp, text, test in CLAIMS:
        cells = []
        for variant, over in (("reported", "all"), ("reported", "success"), ("known", "all")):
            c = cell(src, exp, variant)
            ok, numbers = test(c, over) if c else (None, "")
            cells.append(f"{verdict(ok)} {numbers}".strip())
        lines.append(f"| {text} | " + " | ".join(cells) + " |")
    if forest:
        parts = [f"{pct(s['success_rate'])} at {v:.0f} m/s (n {s['n_runs']})"
                 for v, s in forest.items()]  # fmt: skip
        ok = len(forest) == 2 and all(s["success_rate"] >= 0.85 for s in forest.values())
        # until both speeds have flown, the claim has no verdict
        said = verdict(ok) if len(forest) == 2 else "incomplete (both speeds not yet flown):"
        lines.append(
            f"| Forest: ≈ 90 % success at both speeds (read: ≥ 85 %) | {said} "
            f"{', '.join(parts)} | | |"
        )
    lines.append("")


def readings_section(src: Source, lines: list[str]) -> None:
    lines += [
        "## Which readings the conclusions depend on (`readings` sweep)",
        "",
        "Each row changes one of the paper's unstated choices from the defaults (depth "
        "perception, contact, eq. 5 gated on |p_{i−w2}| < σs over both sides, eq. 1's norm "
        "clamp, β = 0.3 m, planar 3×3 start); every cell is the claim's verdict by the rules "
        "above with its numbers (difference [95 % CI] over all runs), n the runs per "
        "controller. `goflock sweep sweeps/readings.toml`. The default and "
        "known-map rows are the main sweeps' studies where the readings sweep did not run them "
        "(the same seeds and settings, so the same flights).",
        "",
        "Columns: " + "; ".join(f"`{key}` {text}" for key, _, text, _ in CLAIMS) + ".",
        "",
        "| reading | n (exp2 / ablation / exp1) | "
        + " | ".join(f"`{key}`" for key, _, _, _ in CLAIMS)
        + " |",
        "|---|---|" + "---|" * len(CLAIMS),
    ]
    any_found = False
    for reading in src.readings():
        cells, counts = [], []
        for exp in EXPERIMENTS:
            c = cell(src, exp, reading)
            counts.append(
                str(min(s["n_runs"] for k, s in c.items() if not k.startswith("_"))) if c else "—"
            )
        for _key, exp, _text, test in CLAIMS:
            c = cell(src, exp, reading)
            ok, numbers = test(c, "all") if c else (None, "")
            cells.append(f"{verdict(ok)} {numbers}".strip())
        if any(n != "—" for n in counts):
            any_found = True
        lines.append(f"| {reading} | {' / '.join(counts)} | " + " | ".join(cells) + " |")
    if not any_found:
        lines.append("")
        lines.append("(No readings cell has run yet.)")
    lines.append("")


def commands_section(src: Source, lines: list[str]) -> None:
    lines += [
        "## Regenerating everything",
        "",
        "Each sweep is one seeded, resumable command, `goflock sweep sweeps/NAME.toml` "
        "(docs/sweeps.md; `--resume` continues an interrupted one; "
        "`--runs N` changes the size, `--set FIELD=VALUE` any Params, Physics or Config field). "
        "Wall times "
        "from each sweep's `sweep.json` (summed over resumed sessions), measured on a 2-core "
        "machine shared with other work:",
        "",
        "| sweep | command | finished studies | wall time | machine |",
        "|---|---|---|---|---|",
    ]
    for name in src.sweeps:
        rec = sweep_record(src, name)
        if not rec:
            lines.append(f"| {name} | `goflock sweep sweeps/{name}.toml` "
                         "| not run with this version | | |")  # fmt: skip
            continue
        mach = rec.get("machine", {})
        done = rec.get("finished", rec.get("studies", []))
        runs = max(json.loads(f.read_text())["runs"] for f in (src.data / name).rglob("study.json"))
        lines.append(
            f"| {name} | `goflock sweep sweeps/{name}.toml --runs {runs} --resume` "
            f"| {len(done)} of {len(rec['studies'])} "
            f"| {rec['wall_s_total'] / 60:.1f} min | {mach.get('cpu_count')} CPU cores, "
            f"{mach.get('backend')}, jax {mach.get('jax')} |"
        )
    lines += [
        "",
        "Each `sweep.json` keeps the command as it ran (these sweeps ran through the Python "
        "modules that the sweep files replaced; the files give the same runs.csv bit for bit, "
        "docs/sweeps.md). Then `goflock report --results RESULTS` collects the summaries "
        "into docs/results/data/ and rewrites this page (`--data` alone rebuilds it from the "
        "committed summaries).",
        "",
    ]


def build(src: Source, notes: dict[str, str]) -> str:
    lines = [
        "# Results: the paper's experiments, reproduced at scale",
        "",
        "Generated by `goflock report` from the summary files in `docs/results/data/` and "
        "the sweep files in `sweeps/`; do not edit by hand (the explanations are hand-written "
        "in `docs/results-notes.md`, which this page includes). Controllers: "
        "`goflock_jax/controllers.py`. Point-mass "
        "dynamics, paper gains (φn = 6, φg = 6, φo = 12, τ = 3, σs = 1.5, β = 0.3, |N| = 3, "
        "δ = 0.5, φmax = 2), 30 Hz navigation, 5 Hz perception, 90 s time limit; eq. 5 gated "
        "on the agent's distance to its nearest obstacle, |p_{i−w2}| < σs (the text's "
        "reading); Experiment 2's pillars placed at random (docs/results/pillars_gaps.md). "
        "Worlds of study seed 1 (`SeedSequence([1, run])`); the McGuire siphon gain was tuned "
        "on seed 0 (controllers.py), so no evaluated world was seen while tuning.",
        "",
    ]
    if notes.get(NOTE_STATUS):
        lines += [f"**{NOTE_STATUS}.** " + notes[NOTE_STATUS], ""]
    runs_section(src, lines)
    claims_section(src, forest_section(src, []), lines)
    table2_section(src, lines)
    if notes.get(NOTE_AV):
        lines += [f"**{NOTE_AV}.** " + notes[NOTE_AV], ""]
    ablation_section(src, lines)
    readings_section(src, lines)
    forest_section(src, lines)
    if notes.get(NOTE_DISCUSSION):
        lines += [f"## {NOTE_DISCUSSION}", "", notes[NOTE_DISCUSSION], ""]
    commands_section(src, lines)
    return "\n".join(lines).rstrip() + "\n"


def write(results, data, sweeps, notes, out) -> int:
    """`goflock report`: collect RESULTS (if given) into DATA, then write OUT from DATA, the
    sweep files in SWEEPS and the hand-written NOTES."""
    data, out, sweeps = Path(data), Path(out), Path(sweeps)
    if not list(sweeps.glob("*.toml")):
        raise ValueError(f"--sweeps {sweeps}: no sweep files (*.toml) there")
    index = report_index(sweeps)
    if results:
        found = collect(Path(results), data, data.parent, index)
        print(f"collected {len(found)} studies into {data}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(build(Source(data, index), read_notes(Path(notes))))
    print(f"wrote {out}")
    return 0
