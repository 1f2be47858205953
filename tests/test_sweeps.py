"""The sweeps on tiny sizes: the settings each fixes, outputs, resume, and the results page."""

import csv
import dataclasses
import json
import shutil

import numpy as np
import pytest

from goflock_jax import metrics
from goflock_jax.params import params_to_dict
from goflock_jax.sweeps import ablation, common, exp1, exp2, forest, readings, report


def args_of(module, argv, runs):
    if module is forest:
        p = common.parser("test", runs=runs)
        p.add_argument("--perception", default="depth")
    elif module is readings:
        p = common.parser("test", runs=runs, seed=common.EVALUATION_SEED)
        p.add_argument("--readings", default=None)
        p.add_argument("--experiments", default=None)
    else:
        p = common.experiment_parser("test", runs=runs)
    return p.parse_args(argv)


def test_each_sweep_fixes_the_papers_settings(tmp_path):
    out = ["--out", str(tmp_path)]
    s1 = exp1.studies(args_of(exp1, out, 200))
    assert list(s1) == ["wall-depth", "wall-known"]
    for perception, s in zip(("depth", "known"), s1.values(), strict=True):
        assert (s.scenario, s.controllers, s.n_agents, s.runs, s.seed) == (
            "wall", ("mcguire", "goflock"), 9, 200, common.EVALUATION_SEED)  # fmt: skip
        assert s.cfg.perception == perception
        assert s.cfg.collision_response == "contact"
    assert common.EVALUATION_SEED != common.TUNING_SEED
    s2 = exp2.studies(args_of(exp2, out, 200))["pillars-depth"]
    assert (s2.scenario, s2.controllers, s2.n_agents) == ("pillars", ("baseline", "goflock"), 9)
    assert float(s2.params.phi_max) == 2.0 and s2.cfg.perception == "depth"
    sa = ablation.studies(args_of(ablation, out, 100))["pillar-depth"]
    assert (sa.scenario, sa.n_agents, sa.cfg.n_neighbours, float(sa.params.tau)) == (
        "pillar", 6, 3, 2.0)  # fmt: skip
    assert sa.controllers == ("ablation-1", "ablation-2", "ablation-3") and sa.runs == 100
    fs = forest.studies(args_of(forest, ["--out", str(tmp_path), "--perception", "known"], 100))
    assert [float(s.params.phi_max) for s in fs.values()] == [1.0, 2.0]
    assert all(s.runs == 200 and s.scenario == "forest" and s.n_agents == 9 for s in fs.values())
    # --set, --perception and --controllers pass through; bad values are clear errors.
    argv = out + ["--set", "t_max=5", "--controllers", "goflock", "--perception", "known"]
    s = exp2.studies(args_of(exp2, argv, 2))
    assert list(s) == ["pillars-known"]
    assert s["pillars-known"].cfg.t_max == 5.0 and s["pillars-known"].controllers == ("goflock",)
    with pytest.raises(ValueError, match="this sweep runs"):
        exp1.studies(args_of(exp1, out + ["--controllers", "baseline"], 2))
    with pytest.raises(ValueError, match="unknown field"):
        exp1.studies(args_of(exp1, out + ["--set", "nope=1"], 2))
    with pytest.raises(ValueError, match="--perception"):
        exp1.studies(args_of(exp1, out + ["--perception", "sonar"], 2))


def test_readings_change_one_factor_at_a_time(tmp_path):
    """Every reading's studies equal the default's but for the one field it names."""
    argv = ["--out", str(tmp_path)]
    st = readings.studies(args_of(readings, argv, 100))
    default = {k.split("/")[1]: v for k, v in st.items() if k.startswith("default/")}
    assert list(default) == ["exp2", "ablation", "exp1"]
    assert default["exp2"].cfg.perception == "depth"
    changed = {
        "eq5_gate-either": ("cfg", "eq5_gate", "either"),
        "eq5_sides-obstacle-ward": ("cfg", "eq5_sides", "obstacle-ward"),
        "eq1_scaling-axis": ("cfg", "eq1_scaling", "axis"),
        "beta-0.1": ("params", "beta", 0.1),
        "beta-0.6": ("params", "beta", 0.6),
        "start_formation-cluster3d": ("cfg", "start_formation", "cluster3d"),
        "collision_response-stop": ("cfg", "collision_response", "stop"),
        "collision_response-pass": ("cfg", "collision_response", "pass"),
        "perception-known": ("cfg", "perception", "known"),
    }
    assert set(changed) | {"default"} == set(readings.READINGS)
    for key, study in st.items():
        reading, experiment = key.split("/")
        ref = default[experiment]
        assert (study.scenario, study.controllers, study.runs, study.seed) == (
            ref.scenario, ref.controllers, 100, common.EVALUATION_SEED)  # fmt: skip
        if reading == "default":
            continue
        where, field, value = changed[reading]
        mine = dataclasses.asdict(study.cfg) | params_to_dict(study.params)
        theirs = dataclasses.asdict(ref.cfg) | params_to_dict(ref.params)
        assert mine[field] == pytest.approx(value) and theirs[field] != mine[field]
        assert {k for k in mine if mine[k] != theirs[k]} == {field}, reading
    with pytest.raises(ValueError, match="--readings"):
        readings.studies(args_of(readings, ["--out", "x", "--readings", "nope"], 2))


def test_forest_unknown_perception_says_what_to_do(tmp_path, capsys):
    argv = ["--out", str(tmp_path), "--runs", "1", "--perception", "sonar"]
    assert common.main_guard(forest.main, argv) == 2
    assert "--perception 'sonar'" in capsys.readouterr().err


def _rows(path):
    with path.open() as f:
        return list(csv.DictReader(f))


TINY = ["--runs", "2", "--set", "t_max=2", "--quiet", "--perception", "known"]


def test_ablation_writes_outputs_resumes_and_reports(tmp_path):
    out = tmp_path / "ablation"
    argv = ["--out", str(out), "--controllers", "ablation-3", *TINY]
    ablation.main(argv)
    study = out / "pillar-known"
    for name in ("runs.csv", "summary.json", "figure.png", "study.json"):
        assert (study / name).exists(), name
    rows = _rows(study / "runs.csv")
    assert [r["run"] for r in rows] == ["0", "1"]
    record = json.loads((out / "sweep.json").read_text())
    assert record["wall_s"]["pillar-known"] > 0 and record["machine"]["cpu_count"] >= 1
    assert record["finished"] == ["pillar-known"]
    # Interrupted after the first run: --resume runs only the missing one, same result.
    with (study / "runs.csv").open() as f:
        lines = f.readlines()
    (study / "runs.csv").write_text("".join(lines[:2]))
    ablation.main(argv + ["--resume"])
    again = _rows(study / "runs.csv")
    assert again == rows
    assert (
        json.loads((out / "sweep.json").read_text())["wall_s"]["pillar-known"]
        > record["wall_s"]["pillar-known"]
    )  # summed over sessions
    # --resume with more runs extends the study; the runs already there stay as they were.
    argv3 = [a if a != "2" else "3" for a in argv]
    ablation.main(argv3 + ["--resume"])
    extended = _rows(study / "runs.csv")
    assert [r["run"] for r in extended] == ["0", "1", "2"] and extended[:2] == rows
    # The results page: collected into small files, then built from them alone.
    data = tmp_path / "docs" / "results" / "data"
    page = tmp_path / "docs" / "results.md"
    assert report.main(["--results", str(tmp_path), "--data", str(data), "--out", str(page)]) == 0
    summary = json.loads((data / "ablation" / "pillar-known" / "summary.json").read_text())
    assert summary["ablation-3"]["n_runs"] == 3 and "all_runs" in summary["ablation-3"]
    assert not (data / "ablation" / "pillar-known" / "runs.csv").exists()  # no raw runs
    text = page.read_text()
    assert "w3/w4 only" in text and "3.20" in text and "not run" in text
    assert "| ablation | pillar-known |" in text and "ablation-3 3" in text
    shutil.rmtree(tmp_path / "ablation")  # rebuilt from the committed summaries alone
    assert report.main(["--data", str(data), "--out", str(page)]) == 0
    assert page.read_text() == text


def test_report_statistics_against_scipy():
    """The claims' Welch CI of a difference equals SciPy's; Wilson's interval by hand."""
    from scipy import stats

    rng = np.random.default_rng(2)
    a, b = rng.normal(2.6, 0.4, 40), rng.normal(3.1, 0.6, 25)
    sa, sb = metrics.mean_std_ci(a), metrics.mean_std_ci(b)
    diff, lo, hi = report.welch(sa, sb)
    ci = stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert diff == pytest.approx(a.mean() - b.mean())
    assert (lo, hi) == pytest.approx((ci.low, ci.high))
    # Wilson interval of 7/10: (p + z²/2n ± z √(p(1-p)/n + z²/4n²)) / (1 + z²/n)
    z, p, n = 1.96, 0.7, 10
    mid, half = (p + z * z / 20) / (1 + z * z / n), z * np.sqrt(p * 0.3 / n + z * z / 400)
    assert report.wilson(7, 10) == pytest.approx((mid - half / (1 + z * z / n),
                                                  mid + half / (1 + z * z / n)))  # fmt: skip
    # A claim on a hand-made cell: GO-Flock's D lower than Baseline's, CI below 0.
    cell = {"goflock": {"n_runs": 40, "all_runs": {"D": sa}},
            "baseline": {"n_runs": 25, "all_runs": {"D": sb}}}  # fmt: skip
    ok, text = dict((k, t) for k, _, _, t in report.CLAIMS)["exp2-D"](cell, "all")
    assert ok is (hi < 0) and f"{diff:+.2f}" in text


@pytest.mark.slow
def test_exp1_exp2_readings_and_forest_tiny(tmp_path):
    summaries = exp1.main(["--out", str(tmp_path / "exp1"), *TINY])
    assert summaries["wall-known"]["mcguire"]["n_runs"] == 2
    assert len(_rows(tmp_path / "exp1" / "wall-known" / "runs.csv")) == 4
    exp2.main(["--out", str(tmp_path / "exp2"), *TINY])
    assert len(_rows(tmp_path / "exp2" / "pillars-known" / "runs.csv")) == 4
    forest.main(["--out", str(tmp_path / "forest"), "--perception", "known", *TINY[:5]])
    for key in ("phi1", "phi2"):
        assert len(_rows(tmp_path / "forest" / key / "runs.csv")) == 4
    argv = ["--out", str(tmp_path / "readings"), *TINY[:5], "--experiments", "ablation",
            "--readings", "perception-known,collision_response-pass"]  # fmt: skip
    readings.main(argv)
    for reading in ("perception-known", "collision_response-pass"):
        assert len(_rows(tmp_path / "readings" / reading / "ablation" / "runs.csv")) == 6
