"""`goflock run` end to end on a tiny world file: outputs, resume, and errors before compiling."""

import csv
import json

import pytest

from goflock_jax import cli

TINY = ["--set", "t_max=3", "--set", "n_neighbours=2", "--set", "grid_cell=1.0",
        "--set", "path_steps=24", "--quiet"]  # fmt: skip


def test_run_writes_outputs_and_resumes(world_file, tmp_path, capsys):
    out = tmp_path / "study"
    args = ["run", "--world", str(world_file), "--runs", "3", "--chunk", "2", "--out", str(out)]
    assert cli.main(args + TINY) == 0
    printed = capsys.readouterr().out
    assert "goflock" in printed and "success" in printed
    summary = json.loads((out / "summary.json").read_text())
    s = summary["goflock"]
    assert s["n_runs"] == 3
    for key in ("success_rate", "collision_rate"):
        assert 0.0 <= s[key] <= 1.0
    for key in ("D", "CS", "AV", "min_interagent", "min_obstacle", "time_to_goal"):
        assert set(s[key]) >= {"mean", "std", "ci95"}
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert [int(r["run"]) for r in rows] == [0, 1, 2]
    assert (out / "figure.png").stat().st_size > 10_000

    # Interrupted after the first chunk: drop the last row, resume, get the same rows back.
    lines = (out / "runs.csv").read_text().splitlines()
    (out / "runs.csv").write_text("\n".join(lines[:-1]) + "\n")
    assert cli.main(args + TINY + ["--resume"]) == 0
    resumed = list(csv.DictReader((out / "runs.csv").open()))
    assert resumed == rows


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--set", "tau=-1"], "Params.tau"),
        (["--set", "n_neighbours=3"], "n_neighbours = 3 must be in [0, 2]"),
        (["--set", "bogus=1"], "unknown field 'bogus'"),
        (["--set", "stop_on_collision=false"], "replaced by Config.collision_response"),
        (["--set", "collision_response=bounce"], "allowed: ['stop', 'pass', 'contact']"),
        (["--controller", "nope"], "--controller 'nope'"),
        (["--speed", "0"], "Params.phi_max"),
        (["--set", "grid_shape=4,4,4"], "does not cover world"),
    ],
)
def test_bad_input_is_a_clear_error(world_file, tmp_path, capsys, extra, message):
    args = ["run", "--world", str(world_file), "--runs", "1", "--out", str(tmp_path / "x")]
    base = ["--quiet", "--set", "grid_cell=1.0", "--set", "n_neighbours=2"]
    assert cli.main(args + base + extra) == 2
    assert message in capsys.readouterr().err


def test_bad_scenario_name(tmp_path, capsys):
    assert cli.main(["run", "--scenario", "moon", "--out", str(tmp_path)]) == 2
    assert "--scenario 'moon'" in capsys.readouterr().err


def test_config_file(world_file, tmp_path, capsys):
    toml = tmp_path / "c.toml"
    toml.write_text("[params]\ntau = -2.0\n")
    args = ["run", "--world", str(world_file), "--config", str(toml), "--out", str(tmp_path)]
    assert cli.main(args) == 2
    assert "Params.tau" in capsys.readouterr().err
