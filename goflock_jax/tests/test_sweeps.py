"""The sweeps on tiny sizes: the settings each fixes, outputs, resume, and the results page."""

import csv
import json

import pytest

from goflock_jax.sweeps import ablation, common, exp1, exp2, forest, report


def args_of(module, argv, runs):
    p = common.parser("test", runs=runs)
    if module is forest:
        p.add_argument("--perception", default="depth")
    return p.parse_args(argv)


def test_each_sweep_fixes_the_papers_settings(tmp_path):
    out = ["--out", str(tmp_path)]
    (s1,) = exp1.studies(args_of(exp1, out, 200)).values()
    assert (s1.scenario, s1.controllers, s1.n_agents, s1.runs) == (
        "wall", ("mcguire", "goflock"), 9, 200)  # fmt: skip
    (s2,) = exp2.studies(args_of(exp2, out, 200)).values()
    assert (s2.scenario, s2.controllers, s2.n_agents) == ("pillars", ("baseline", "goflock"), 9)
    assert float(s2.params.phi_max) == 2.0
    (sa,) = ablation.studies(args_of(ablation, out, 100)).values()
    assert (sa.scenario, sa.n_agents, sa.cfg.n_neighbours, float(sa.params.tau)) == (
        "pillar", 6, 3, 2.0)  # fmt: skip
    assert sa.controllers == ("ablation-1", "ablation-2", "ablation-3")
    assert sa.cfg.collision_response == "pass" and sa.runs == 100
    fs = forest.studies(args_of(forest, out + ["--perception", "known"], 100))
    assert [float(s.params.phi_max) for s in fs.values()] == [1.0, 2.0]
    assert all(s.runs == 200 and s.scenario == "forest" and s.n_agents == 9 for s in fs.values())
    # --set and --controllers pass through; bad values are clear errors.
    s = exp2.studies(args_of(exp2, out + ["--set", "t_max=5", "--controllers", "goflock"], 2))
    assert s["pillars"].cfg.t_max == 5.0 and s["pillars"].controllers == ("goflock",)
    with pytest.raises(ValueError, match="this sweep runs"):
        exp1.studies(args_of(exp1, out + ["--controllers", "baseline"], 2))
    with pytest.raises(ValueError, match="unknown field"):
        exp1.studies(args_of(exp1, out + ["--set", "nope=1"], 2))


def test_forest_unknown_perception_says_what_to_do(tmp_path, capsys):
    argv = ["--out", str(tmp_path), "--runs", "1", "--perception", "sonar"]
    assert common.main_guard(forest.main, argv) == 2
    assert "--perception 'sonar'" in capsys.readouterr().err


def _rows(path):
    with path.open() as f:
        return list(csv.DictReader(f))


TINY = ["--runs", "2", "--set", "t_max=2", "--quiet"]


def test_ablation_writes_outputs_resumes_and_reports(tmp_path):
    out = tmp_path / "ablation"
    argv = ["--out", str(out), "--controllers", "ablation-3", *TINY]
    ablation.main(argv)
    study = out / "pillar"
    for name in ("runs.csv", "summary.json", "figure.png", "study.json"):
        assert (study / name).exists(), name
    rows = _rows(study / "runs.csv")
    assert [r["run"] for r in rows] == ["0", "1"]
    record = json.loads((out / "sweep.json").read_text())
    assert record["wall_s"]["pillar"] > 0 and record["machine"]["cpu_count"] >= 1
    # Interrupted after the first run: --resume runs only the missing one, same result.
    with (study / "runs.csv").open() as f:
        lines = f.readlines()
    (study / "runs.csv").write_text("".join(lines[:2]))
    ablation.main(argv + ["--resume"])
    again = _rows(study / "runs.csv")
    assert again == rows
    assert (
        json.loads((out / "sweep.json").read_text())["wall_s"]["pillar"]
        > record["wall_s"]["pillar"]
    )  # summed over sessions
    # The results page regenerates from these outputs.
    page = tmp_path / "docs" / "results.md"
    assert report.main(["--results", str(tmp_path), "--out", str(page)]) == 0
    text = page.read_text()
    assert "w3/w4 only" in text and "3.20" in text and "not run yet" in text
    assert (tmp_path / "docs" / "results" / "ablation.png").exists()


@pytest.mark.slow
def test_exp1_exp2_and_forest_tiny(tmp_path):
    summaries = exp1.main(["--out", str(tmp_path / "exp1"), *TINY])
    assert summaries["wall"]["mcguire"]["n_runs"] == 2
    assert len(_rows(tmp_path / "exp1" / "wall" / "runs.csv")) == 4
    exp2.main(["--out", str(tmp_path / "exp2"), *TINY])
    assert len(_rows(tmp_path / "exp2" / "pillars" / "runs.csv")) == 4
    forest.main(["--out", str(tmp_path / "forest"), "--perception", "known", *TINY])
    for key in ("phi1", "phi2"):
        assert len(_rows(tmp_path / "forest" / key / "runs.csv")) == 4
