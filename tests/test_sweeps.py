"""The study files in sweeps/: each defines the paper's studies as the Python sweeps did, bad
files are clear errors, outputs, resume, and the results page."""

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from goflock_jax import cli, geometry, metrics, scenarios
from goflock_jax import world as world_lib
from goflock_jax.experiment import RUN_FIELDS
from goflock_jax.params import make_config, make_params, params_to_dict
from goflock_jax.studies import report
from goflock_jax.studies.sweep import load_sweep

SWEEPS = Path(__file__).resolve().parents[1] / "sweeps"

# The studies as the Python sweep modules defined them before they became files (written out by
# hand from goflock_jax/sweeps/{common,exp1,exp2,ablation,forest,readings}.py at 109b014):
# the experiment's scenario, controllers, drones and fixed settings...
EXPERIMENT = {
    "exp1": ("wall", ("mcguire", "goflock"), 9, {}, {}),
    "exp2": ("pillars", ("baseline", "goflock"), 9, {"phi_max": 2.0}, {}),
    "ablation": ("pillar", ("ablation-1", "ablation-2", "ablation-3"), 6, {"tau": 2.0},
                 {"n_neighbours": 3}),
}  # fmt: skip
REPORTED = {"perception": "depth", "collision_response": "contact"}
READINGS = {  # reading -> (params, config) changed from the reported setting
    "default": ({}, {}),
    "collision_response-pass": ({}, {"collision_response": "pass"}),
    "eq5_gate-either": ({}, {"eq5_gate": "either"}),
    "eq5_sides-obstacle-ward": ({}, {"eq5_sides": "obstacle-ward"}),
    "collision_response-stop": ({}, {"collision_response": "stop"}),
    "eq1_scaling-axis": ({}, {"eq1_scaling": "axis"}),
    "beta-0.1": ({"beta": 0.1}, {}),
    "beta-0.6": ({"beta": 0.6}, {}),
    "start_formation-cluster3d": ({}, {"start_formation": "cluster3d"}),
    "perception-known": ({}, {"perception": "known"}),
}


def _main_cells(experiment, runs):
    scenario, ctrls, agents, params, cfg = EXPERIMENT[experiment]
    return {
        f"{scenario}-{p}": (scenario, ctrls, agents, runs, 1, params,
                            {**cfg, "perception": p, "collision_response": "contact"})
        for p in ("depth", "known")
    }  # fmt: skip


# ...and per sweep: {cell: (scenario, controllers, agents, runs, seed, params, config)}, in run
# order. The forest's cells were 2 x --runs flights (two layouts); the file's runs are per cell.
EXPECTED = {
    "exp1": _main_cells("exp1", 200),
    "exp2": _main_cells("exp2", 200),
    "ablation": _main_cells("ablation", 100),
    "forest": {
        f"phi{v}": ("forest", ("goflock",), 9, 200, 0, {"phi_max": float(v)},
                    {"perception": "depth", "collision_response": "stop"})
        for v in (1, 2)
    },
    "readings": {
        f"{r}/{e}": (EXPERIMENT[e][0], EXPERIMENT[e][1], EXPERIMENT[e][2], 100, 1,
                     {**EXPERIMENT[e][3], **READINGS[r][0]},
                     {**EXPERIMENT[e][4], **REPORTED, **READINGS[r][1]})
        for r in READINGS for e in ("exp2", "ablation", "exp1")
    },
}  # fmt: skip


@pytest.mark.parametrize("name", list(EXPECTED))
def test_each_sweep_file_defines_the_studies_the_python_sweeps_did(name):
    sweep = load_sweep(SWEEPS / f"{name}.toml")
    assert sweep.name == name
    assert list(sweep.cells) == list(EXPECTED[name])
    defaults_params = params_to_dict(make_params())
    for key, cell in sweep.cells.items():
        scenario, ctrls, agents, runs, seed, params, cfg = EXPECTED[name][key]
        s = cell.study
        assert (s.scenario, s.controllers, s.n_agents, s.runs, s.seed, s.world_files) == (
            scenario, ctrls, agents, runs, seed, ())  # fmt: skip
        assert s.chunk == 16
        # the flat settings above, grouped (test_config checks the grouping field by field)
        want_cfg = make_config({**cfg, "grid_shape": scenarios.SCENARIO_GRID[scenario]})
        assert s.cfg == want_cfg, key
        assert params_to_dict(s.params) == pytest.approx({**defaults_params, **params}), key


def test_each_main_cell_feeds_the_report():
    """Every reported / known / readings / forest entry of the page is some cell's."""
    from goflock_jax.studies.sweep import report_index

    index = report_index(SWEEPS)
    for exp, scenario in (("exp1", "wall"), ("exp2", "pillars"), ("ablation", "pillar")):
        assert index[f"{exp}:reported"]["cell"] == f"{scenario}-depth"
        assert index[f"{exp}:known"]["cell"] == f"{scenario}-known"
        assert index[f"{exp}:default"]["same_as"] == f"{exp}/{scenario}-depth"
        assert index[f"{exp}:perception-known"]["same_as"] == f"{exp}/{scenario}-known"
        for reading in READINGS:
            assert index[f"{exp}:{reading}"]["cell"] == f"{reading}/{exp}"
    assert [e["figure"] for e in index["_figures"]] == ["ablation", "exp1", "exp2", "forest"]
    assert index["_sweeps"] == {"ablation": 100, "exp1": 200, "exp2": 200, "forest": 200,
                                "readings": 100}  # fmt: skip


def _write(tmp_path, text):
    path = tmp_path / "study.toml"
    path.write_text(text)
    return path


GOOD = """
name = "mine"
runs = 3
seed = 7
[parts.base]
scenario = "pillar"
controllers = ["goflock"]
agents = 4
settings = { tau = 2.0, collision_response = "contact" }
[cells.a]
parts = ["base"]
settings = { perception = "known", camera.width = 24 }
[cells.b]
parts = ["base"]
runs = 5
settings = { collision_response = "pass" }
"""


def test_a_new_study_is_a_new_file(tmp_path):
    """Parts merge in order, settings field by field; --runs, --set, --cells, --controllers."""
    sweep = load_sweep(_write(tmp_path, GOOD))
    a, b = sweep.cells["a"].study, sweep.cells["b"].study
    assert (sweep.name, a.runs, b.runs, a.seed, a.n_agents, a.scenario) == (
        "mine", 3, 5, 7, 4, "pillar")  # fmt: skip
    assert (a.cfg.collision_response, b.cfg.collision_response) == ("contact", "pass")
    assert a.cfg.perception == "known" and a.cfg.camera.width == 24
    assert float(a.params.tau) == 2.0 == float(b.params.tau)
    sweep = load_sweep(_write(tmp_path, GOOD), runs=2, sets=["t_max=5"], cells="b",
                       controllers="goflock")  # fmt: skip
    assert list(sweep.cells) == ["b"]
    assert sweep.cells["b"].study.runs == 2 and sweep.cells["b"].study.cfg.t_max == 5.0


def test_a_sweep_file_with_worlds(tmp_path, world_file):
    text = GOOD.replace('scenario = "pillar"', f'worlds = ["{world_file}"]').replace(
        "agents = 4\n", ""
    )
    study = load_sweep(_write(tmp_path, text)).cells["a"].study
    assert study.scenario is None and study.world_files == (str(world_file),)
    assert study.cfg.planner.grid_shape == geometry.grid_shape_for_bounds(
        world_lib.load_world(world_file).bounds, study.cfg.planner.grid_cell
    )


@pytest.mark.parametrize(
    "change, message",
    [
        (("runs = 3", "runz = 3"), r"unknown key 'runz'; allowed: \['name'"),
        (("agents = 4", "agent = 4"), r"parts.base: unknown key 'agent'"),
        (('scenario = "pillar"', 'scenario = "moon"'), r"scenario = 'moon'; allowed: \["),
        (('["goflock"]', '["goflok"]'), r"controllers = \['goflok'\]; allowed"),
        (("tau = 2.0", "taux = 2.0"), r"cells.a: settings: unknown field 'taux'"),
        (("tau = 2.0", "tau = -1.0"), r"cells.a: Params.tau = -1.0 is outside"),
        (('perception = "known"', 'perception = "sonar"'), r"cells.a: .*perception.*sonar"),
        (('parts = ["base"]\nsettings = { perception', 'parts = ["bas"]\nsettings = { perception'),
         r"cells.a: parts: unknown part 'bas'; defined: \['base'\]"),
        (("runs = 3", 'runs = "3"'), r"runs = '3' must be an integer"),
        (("runs = 3", "runs = 0"), r"runs = 0 must be an integer >= 1"),
        (("agents = 4", "agents = 1"), r"cells.a: .*n_neighbours"),
    ],
)  # fmt: skip
def test_bad_sweep_files_are_clear_errors(tmp_path, change, message):
    path = _write(tmp_path, GOOD.replace(*change, 1))
    with pytest.raises(ValueError, match=message) as err:
        load_sweep(path)
    assert str(path) in str(err.value)


def test_bad_options_are_clear_errors(tmp_path, capsys):
    path = _write(tmp_path, GOOD)
    with pytest.raises(ValueError, match="--cells 'z'"):
        load_sweep(path, cells="z")
    with pytest.raises(ValueError, match="this cell runs"):
        load_sweep(path, controllers="baseline")
    with pytest.raises(ValueError, match="unknown field 'nope'"):
        load_sweep(path, sets=["nope=1"])
    assert cli.main(["sweep", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def _rows(path):
    with path.open() as f:
        return list(csv.DictReader(f))


# ablation.toml's known-map cell, mode 3 only, 2 s flights; chunk = 1 so that 2 runs, the
# resumed one and the third all fly one compiled batch shape
TINY_ABLATION = """
runs = 2
seed = 1
chunk = 1
[cells.pillar-known]
scenario = "pillar"
controllers = ["ablation-3"]
agents = 6
[cells.pillar-known.settings]
tau = 2.0
n_neighbours = 3
collision_response = "contact"
perception = "known"
t_max = 2.0
"""


def test_sweep_writes_outputs_resumes_and_reports(tmp_path):
    out = tmp_path / "ablation"
    argv = ["sweep", str(_write(tmp_path, TINY_ABLATION)), "--out", str(out), "--runs", "2",
            "--quiet"]  # fmt: skip
    assert cli.main(argv) == 0
    study = out / "pillar-known"
    for name in ("runs.csv", "summary.json", "figure.png", "study.json"):
        assert (study / name).exists(), name
    rows = _rows(study / "runs.csv")
    assert [r["run"] for r in rows] == ["0", "1"]
    record = json.loads((out / "sweep.json").read_text())
    assert record["wall_s"]["pillar-known"] > 0 and record["machine"]["cpu_count"] >= 1
    assert record["finished"] == ["pillar-known"] and record["command"].startswith("goflock sweep")
    # Interrupted after the first run: --resume runs only the missing one, same result.
    with (study / "runs.csv").open() as f:
        lines = f.readlines()
    (study / "runs.csv").write_text("".join(lines[:2]))
    assert cli.main(argv + ["--resume"]) == 0
    assert _rows(study / "runs.csv") == rows
    assert (
        json.loads((out / "sweep.json").read_text())["wall_s"]["pillar-known"]
        > record["wall_s"]["pillar-known"]
    )  # summed over sessions
    # --resume with more runs extends the study; the runs already there stay as they were.
    argv3 = [a if a != "2" else "3" for a in argv]
    assert cli.main(argv3 + ["--resume"]) == 0
    extended = _rows(study / "runs.csv")
    assert [r["run"] for r in extended] == ["0", "1", "2"] and extended[:2] == rows
    # The results page: collected into small files, then built from them alone; the notes
    # page's sections are included.
    data = tmp_path / "docs" / "results" / "data"
    page, notes = tmp_path / "docs" / "results.md", tmp_path / "notes.md"
    notes.write_text("# notes\n\n## Where and why we differ\n\nBecause\nof this.\n")
    argv = ["report", "--results", str(tmp_path), "--data", str(data), "--out", str(page),
            "--sweeps", str(SWEEPS), "--notes", str(notes)]  # fmt: skip
    assert cli.main(argv) == 0
    summary = json.loads((data / "ablation" / "pillar-known" / "summary.json").read_text())
    assert summary["ablation-3"]["n_runs"] == 3 and "all_runs" in summary["ablation-3"]
    assert not (data / "ablation" / "pillar-known" / "runs.csv").exists()  # no raw runs
    text = page.read_text()
    assert "w3/w4 only" in text and "3.20" in text and "not run" in text
    assert "| ablation | pillar-known |" in text and "ablation-3 3" in text
    assert "## Where and why we differ\n\nBecause of this.\n" in text
    assert "State of this page" not in text  # a section the notes do not have is left out
    shutil.rmtree(tmp_path / "ablation")  # rebuilt from the committed summaries alone
    assert cli.main(argv[:1] + argv[3:]) == 0
    assert page.read_text() == text


def test_report_of_the_committed_data_is_the_committed_page(tmp_path):
    """docs/results.md is what `goflock report` makes of docs/results/data and the notes."""
    root = SWEEPS.parent
    out = tmp_path / "results.md"
    report.write(None, root / "docs/results/data", SWEEPS, root / "docs/results-notes.md", out)
    assert out.read_text() == (root / "docs/results.md").read_text()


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
def test_exp1_sweep_file_runs(tmp_path):
    """`goflock sweep sweeps/exp1.toml --runs 2`: both cells, full flights, as the file says."""
    out = tmp_path / "exp1"
    assert cli.main(["sweep", str(SWEEPS / "exp1.toml"), "--runs", "2", "--out", str(out),
                     "--quiet"]) == 0  # fmt: skip
    record = json.loads((out / "sweep.json").read_text())
    assert record["finished"] == ["wall-depth", "wall-known"]
    for cell in ("wall-depth", "wall-known"):
        rows = _rows(out / cell / "runs.csv")
        assert [(r["controller"], r["run"]) for r in rows] == [
            ("mcguire", "0"), ("mcguire", "1"), ("goflock", "0"), ("goflock", "1")]  # fmt: skip
        assert json.loads((out / cell / "study.json").read_text())["config"]["t_max"] == 90.0


def test_the_documented_example_is_a_valid_sweep_file(tmp_path, world_file):
    """docs/sweeps.md's complete example loads (with its world and gains files in place)."""
    doc = (SWEEPS.parent / "docs" / "sweeps.md").read_text()
    example = doc.split("```toml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "sweeps").mkdir()
    (tmp_path / "worlds").mkdir()
    (tmp_path / "docs" / "tuned").mkdir(parents=True)
    shutil.copyfile(world_file, tmp_path / "worlds" / "hall.json")
    gains = SWEEPS.parent / "docs" / "tuned" / "pillars-grad.json"
    shutil.copyfile(gains, tmp_path / "docs" / "tuned" / "pillars-grad.json")
    (tmp_path / "sweeps" / "windy.toml").write_text(example)
    sweep = load_sweep(tmp_path / "sweeps" / "windy.toml")
    assert sweep.name == "windy-pillars"
    assert list(sweep.cells) == ["calm", "noisy", "noise-sweep", "my-worlds"]
    assert sweep.cells["noise-sweep"].study.vary == {"pos_noise_std": (0.0, 0.5, 1.0)}
    noisy = sweep.cells["noisy"].study
    assert noisy.cfg.camera.width == 96 and noisy.cfg.perception == "depth"
    assert noisy.controllers == ("baseline", "goflock") and noisy.runs == 50
    mine = sweep.cells["my-worlds"].study
    assert mine.runs == 10 and mine.scenario is None and len(mine.world_files) == 1


def test_resume_with_more_controllers_flies_only_the_added_ones(tmp_path):
    """--resume with a controller more than the folder holds: the row there (made up, so a
    second flight of it would show) stays as it was, and the added controller's rows equal
    those of a sweep of it alone; a resume that changes anything else is still an error."""
    # ablation-3 is added: the test above has compiled its program (the same static shapes)
    text = TINY_ABLATION.replace('["ablation-3"]', '["ablation-2", "ablation-3"]')
    path = _write(tmp_path, text)
    argv = ["sweep", str(path), "--runs", "1", "--quiet"]
    out, alone = tmp_path / "out" / "pillar-known", tmp_path / "alone"
    out.mkdir(parents=True)
    held = load_sweep(path, runs=1, controllers="ablation-2").cells["pillar-known"].study
    (out / "study.json").write_text(json.dumps(held.describe()))
    flags = ("success", "arrived", "planner_converged", "collision", "obstacle_collision")
    made_up = {f: "0.5" for f in RUN_FIELDS} | {f: str(f in flags[:3]) for f in flags} | {
        "controller": "ablation-2", "run": "0", "world": "pillar", "collision_response": "contact",
        "interagent_collision": "False"}  # fmt: skip
    with (out / "runs.csv").open("w", newline="") as f:
        csv.DictWriter(f, fieldnames=RUN_FIELDS).writeheader()
        csv.DictWriter(f, fieldnames=RUN_FIELDS).writerow(made_up)
    resume = argv + ["--out", str(out.parent), "--resume"]
    assert cli.main(resume + ["--set", "t_max=3"]) == 2  # another study: not resumed
    assert cli.main(resume) == 0
    assert cli.main(argv + ["--out", str(alone), "--controllers", "ablation-3"]) == 0
    assert _rows(out / "runs.csv") == [made_up] + _rows(alone / "pillar-known" / "runs.csv")
    assert json.loads((out / "study.json").read_text())["controllers"] == [
        "ablation-2", "ablation-3"]  # fmt: skip
