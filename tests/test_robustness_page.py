"""The robustness page from several results folders (`studies.robustness.collect`): the cells
of folders with different controllers merge; a point in two folders takes each run id once,
and only when their study.json agree on all but the controllers and the run count, otherwise a
ValueError names both folders and the field; the header lists each folder's command.

The folders are written here as a sweep would write them (study.json from the sweep file's
Study, runs.csv rows made up per run), so nothing flies; the reference counts, success rates
and Wilson intervals are computed from those rows by hand and with SciPy."""

import csv
import json

import numpy as np
import pytest
from scipy import stats

from goflock_jax.experiment import RUN_FIELDS
from goflock_jax.studies import robustness
from goflock_jax.studies.report import LABEL
from goflock_jax.studies.sweep import load_sweep
from goflock_jax.variation import value_text

SWEEP = """
name = "rob"
page = "robustness"
runs = 4
seed = 1
cross = [["pillars"], ["pos_noise_std", "comm_delay"]]
[parts.pillars]
scenario = "pillars"
controllers = ["goflock", "baseline", "olfati-saber"]
agents = 9
settings = { perception = "depth", collision_response = "contact" }
[parts.pos_noise_std]
vary = { pos_noise_std = [0.0, 0.5, 1.0] }
[parts.comm_delay]
vary = { comm_delay = [0.0, 0.2] }
"""
NOISE = "pillars/pos_noise_std"


def flight(controller, run, value):
    """A made-up runs.csv row: the same (controller, run, value) gives the same row in any
    folder, as run r is the same flight at any run count."""
    rng = np.random.default_rng([sum(map(ord, controller)), run, round(1000 * value)])
    success = bool(rng.random() < 0.6)
    return {
        "controller": controller, "run": run, "world": f"pillars:{run}",
        "collision_response": "contact", "success": success, "collision": not success,
        "obstacle_collision": not success, "interagent_collision": False, "arrived": True,
        "D": 3.0, "CS": float(rng.uniform(0.5, 0.9)), "AV": float(rng.uniform(0.8, 1.4)),
        "min_interagent": 1.0, "min_obstacle": 0.5, "time_to_goal": 30.0, "duration": 30.0,
        "planner_converged": True,
    }  # fmt: skip


def fake_results(folder, sweep_path, runs, controllers, cells=None, sets=(), edit=None):
    """A results folder of the sweep's cells (all, or ``cells``) with ``runs`` runs of each
    controller at each value; ``edit`` changes each study.json (a dict) before it is written.
    Returns the rows written, per cell."""
    sweep = load_sweep(sweep_path, runs=runs, sets=sets, controllers=controllers, cells=cells)
    written = {}
    for key, cell in sweep.cells.items():
        study = cell.study.describe()
        if edit:
            edit(study)
        ((field, values),) = study["vary"].items()
        rows = [
            {**flight(c, r, v), field: value_text(v)}
            for c in study["controllers"] for v in values for r in range(runs)
        ]  # fmt: skip
        (folder / key).mkdir(parents=True)
        (folder / key / "study.json").write_text(json.dumps(study))
        with (folder / key / "runs.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=RUN_FIELDS + [field])
            writer.writeheader()
            writer.writerows(rows)
        written[key] = rows
    record = {"command": f"goflock sweep rob.toml --out {folder}", "wall_s_total": 90.0,
              "machine": {"cpu_count": 2, "jax": "0.10.2"}}  # fmt: skip
    (folder / "sweep.json").write_text(json.dumps(record))
    return written


@pytest.fixture
def sweep_path(tmp_path):
    path = tmp_path / "rob.toml"
    path.write_text(SWEEP)
    return path


def page_of(tmp_path, sweep_path, *folders):
    out = tmp_path / "docs" / "robustness.md"
    out.parent.mkdir(exist_ok=True)
    robustness.write(list(folders), sweep_path, out, figures=False)
    data = json.loads((out.parent / "robustness" / "data.json").read_text())
    return out.read_text(), data


def check_point(point, rows):
    """A point's counts, Wilson interval and CS mean against its rows, one per run id."""
    by_run = {r["run"]: r for r in rows}
    assert len(by_run) == len(rows)  # the reference itself holds each run once
    k, n = sum(r["success"] for r in rows), len(rows)
    assert (point["n"], point["successes"]) == (n, k)
    ci = stats.binomtest(k, n).proportion_ci(method="wilson")
    assert point["success_ci"] == pytest.approx([ci.low, ci.high], abs=1e-4)  # z = 1.96
    assert point["CS"]["mean"] == pytest.approx(np.mean([r["CS"] for r in rows]))
    assert point["AV"]["n"] == n


def test_folders_of_different_controllers_merge(tmp_path, sweep_path):
    a = fake_results(tmp_path / "a", sweep_path, 3, "goflock,baseline")
    b = fake_results(tmp_path / "b", sweep_path, 5, "olfati-saber")
    text, data = page_of(tmp_path, sweep_path, tmp_path / "a", tmp_path / "b")
    assert data["controllers"] == ["goflock", "baseline", "olfati-saber"]
    for key, field, value in ((NOISE, "pos_noise_std", 0.5), ("pillars/comm_delay",
                              "comm_delay", 0.2)):  # fmt: skip
        for controller, rows in (("goflock", a[key]), ("olfati-saber", b[key])):
            mine = [r for r in rows if r["controller"] == controller and r[field] == str(value)]
            assert mine  # the reference is not empty
            check_point(data["points"][f"pillars|{field}|{controller}|{value}"], mine)
        assert data["cells"][key]["runs"] == "3 to 5"  # per point: 3 of A's, 5 of B's
    assert list(data["cells"]) == [NOISE, "pillars/comm_delay"]  # one row per cell
    assert f"`{tmp_path / 'a'}`: `goflock sweep rob.toml --out {tmp_path / 'a'}`, 1.5 min" in text
    assert f"`{tmp_path / 'b'}`: `goflock sweep rob.toml --out {tmp_path / 'b'}`, 1.5 min" in text
    for controller, n in (("olfati-saber", 5), ("goflock", 3)):  # each point's own count
        assert f"| pillars | {LABEL.get(controller, controller)} | 0.5 | {n} |" in text
    assert "3 to 5 runs per point" in text


def test_the_page_names_what_no_folder_has_flown(tmp_path, sweep_path):
    fake_results(tmp_path / "a", sweep_path, 4, "goflock,baseline", cells=NOISE)
    text, data = page_of(tmp_path, sweep_path, tmp_path / "a")
    assert data["not_flown"] == {"cells": ["pillars/comm_delay"],
                                 "controllers": {NOISE: ["olfati-saber"]}}  # fmt: skip
    assert ("**Not flown yet** (the sweep file has them): the cells pillars/comm_delay; "
            f"olfati-saber in {NOISE}.") in text  # fmt: skip
    # a second folder with the missing controller and cell: nothing left to name
    fake_results(tmp_path / "b", sweep_path, 4, "olfati-saber")
    fake_results(tmp_path / "c", sweep_path, 4, "goflock,baseline", cells="pillars/comm_delay")
    text, data = page_of(tmp_path, sweep_path, *(tmp_path / x for x in "abc"))
    assert data["not_flown"] == {"cells": [], "controllers": {}}
    assert "Not flown yet" not in text


def test_a_point_in_two_folders_takes_each_run_once(tmp_path, sweep_path):
    """A's goflock runs 0-2, C's 0-5 of the same study (C also flew a value A did not): the
    point holds runs 0-5 once each."""

    def more_values(study):
        study["vary"]["pos_noise_std"].append(1.5)

    a = fake_results(tmp_path / "a", sweep_path, 3, "goflock,baseline")
    c = fake_results(tmp_path / "c", sweep_path, 6, "goflock", cells=NOISE, edit=more_values)
    _, data = page_of(tmp_path, sweep_path, tmp_path / "a", tmp_path / "c")
    assert data["factors"]["pos_noise_std"] == [0.0, 0.5, 1.0, 1.5]
    for value in (0.0, 0.5, 1.0, 1.5):
        flown = [r for r in a[NOISE] + c[NOISE] if r["controller"] == "goflock"]
        once = list(
            {r["run"]: r for r in flown if r["pos_noise_std"] == value_text(value)}.values()
        )
        assert len(once) == 6
        check_point(data["points"][f"pillars|pos_noise_std|goflock|{value_text(value)}"], once)
    baseline = [r for r in a[NOISE] if r["controller"] == "baseline" and r["pos_noise_std"] == "1"]
    check_point(data["points"]["pillars|pos_noise_std|baseline|1"], baseline)
    assert data["cells"][NOISE]["runs"] == "3 to 6"
    assert data["cells"]["pillars/comm_delay"]["runs"] == 3  # C did not fly it


@pytest.mark.parametrize(
    "sets, edit, field",
    [
        (["t_max=60"], None, "config.t_max (90.0 and 60.0)"),
        ((), lambda s: s.update(seed=2), "seed (1 and 2)"),
        ((), lambda s: s.update(n_agents=6), "n_agents (9 and 6)"),
        (["phi_max=1.5"], None, "params.phi_max"),
    ],
)
def test_a_point_from_two_different_studies_is_an_error(tmp_path, sweep_path, sets, edit, field):
    fake_results(tmp_path / "a", sweep_path, 3, "goflock,baseline")
    fake_results(tmp_path / "d", sweep_path, 2, "goflock", sets=sets, edit=edit)
    a, d = tmp_path / "a" / NOISE, tmp_path / "d" / NOISE
    with pytest.raises(ValueError) as err:
        page_of(tmp_path, sweep_path, tmp_path / "a", tmp_path / "d")
    message = str(err.value)
    assert f"{a} and {d} both hold goflock at pos_noise_std = 0" in message
    assert f"differ in {field}" in message


def test_other_settings_for_other_controllers_merge_as_rows_of_their_own(tmp_path, sweep_path):
    fake_results(tmp_path / "a", sweep_path, 3, "goflock,baseline")
    b = fake_results(tmp_path / "b", sweep_path, 4, "olfati-saber", sets=["t_max=60"])
    text, data = page_of(tmp_path, sweep_path, tmp_path / "a", tmp_path / "b")
    label = f"{NOISE} ({tmp_path / 'b'})"
    assert (data["cells"][NOISE]["t_max"], data["cells"][label]["t_max"]) == (90.0, 60.0)
    assert (data["cells"][NOISE]["runs"], data["cells"][label]["runs"]) == (3, 4)
    mine = [r for r in b[NOISE] if r["controller"] == "olfati-saber" and r["pos_noise_std"] == "0"]
    check_point(data["points"]["pillars|pos_noise_std|olfati-saber|0"], mine)
    assert f"| {label} | pillars | pos_noise_std | depth | contact | 60 |" in text


def test_bad_results_folders_are_clear_errors(tmp_path, sweep_path, capsys):
    fake_results(tmp_path / "a", sweep_path, 3, "goflock")
    out = str(tmp_path / "docs" / "robustness.md")
    base = ["--sweep", str(sweep_path), "--out", out, "--results", str(tmp_path / "a")]
    assert robustness.main(base + [str(tmp_path / "nowhere")]) == 2
    assert f"--results {tmp_path / 'nowhere'}: no such folder" in capsys.readouterr().err
    assert robustness.main(base + [str(tmp_path / "a")]) == 2
    assert f"--results {tmp_path / 'a'}: given twice" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert robustness.main(base[:-1] + [str(tmp_path / "empty")]) == 2
    assert "no cell of" in capsys.readouterr().err
    (tmp_path / "docs").mkdir()
    assert robustness.main(base) == 0  # one folder, as before: "Command:", not "Commands"
    assert "Command: `goflock sweep rob.toml" in (tmp_path / "docs" / "robustness.md").read_text()
