"""Faults: a study killed at random moments resumes to the uninterrupted runs.csv; a runs.csv cut
mid-write is repaired on --resume; an output folder that cannot be written is refused before
any flight."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from goflock_jax import cli, experiment, parallel

TINY = ["--set", "t_max=2", "--set", "n_neighbours=2", "--set", "grid_cell=1.0",
        "--set", "path_steps=24", "--quiet"]  # fmt: skip


def _args(world_file, out, runs=4, chunk=2):
    return ["run", "--world", str(world_file), "--runs", str(runs), "--chunk", str(chunk),
            "--set", "pos_noise_std=0.1", "--out", str(out), *TINY]  # fmt: skip


@pytest.fixture(scope="module")
def reference(world_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    assert cli.main(_args(world_file, out)) == 0
    return (out / "runs.csv").read_bytes()


def _cut(data: bytes, where: str) -> bytes:
    lines = data.split(b"\n")
    if where == "last field":  # "True\r" of the last row -> "Tr"
        return b"\n".join(lines[:-2]) + b"\n" + lines[-2][:-3]
    if where == "mid-row":  # the second row cut in its middle
        return b"\n".join(lines[:2]) + b"\n" + lines[2][: len(lines[2]) // 2]
    if where == "the header":
        return lines[0][:13]
    raise ValueError(where)


@pytest.mark.parametrize("where", ["last field", "mid-row", "the header"])
def test_a_row_cut_mid_write_is_repaired_on_resume(world_file, reference, tmp_path, where):
    """A row cut in its last field has the right number of fields: only the missing newline
    tells that it is incomplete. --resume drops it, reruns it, and the file is
    byte for byte the uninterrupted one."""
    out = tmp_path / "s"
    out.mkdir()
    (out / "runs.csv").write_bytes(_cut(reference, where))
    assert cli.main(_args(world_file, out) + ["--resume"]) == 0
    assert (out / "runs.csv").read_bytes() == reference


def test_an_unwritable_output_folder_is_refused_before_any_flight(
    world_file, tmp_path, monkeypatch, capsys
):
    def boom(*args, **kwargs):
        raise AssertionError("a flight started")

    monkeypatch.setattr(parallel, "chunk_runner", boom)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert cli.main(_args(world_file, blocker / "out")) == 2
    err = capsys.readouterr().err
    assert f"--out {blocker / 'out'}: cannot write there" in err
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert cli.main(_args(world_file, locked)) == 2
        assert "cannot write there" in capsys.readouterr().err


# The bench that writes docs/faults.json (GOFLOCK_FAULTS_JSON set) kills a 24-run study 20
# times; the CI run kills a 12-run one 6 times: the same start-up and mid-flight kills, each a
# fresh interpreter (most of the test's time).
BENCH = bool(os.environ.get("GOFLOCK_FAULTS_JSON"))
RUNS, KILLS = (24, 20) if BENCH else (12, 6)


def _command(world_file, out, resume):
    args = _args(world_file, out, runs=RUNS, chunk=1) + (["--resume"] if resume else [])
    return [sys.executable, "-m", "goflock_jax.cli", *args]


def _lines(path) -> int:
    return path.read_bytes().count(b"\n") if path.exists() else 0


def _run_timed(cmd, env, path) -> tuple[float, float]:
    """(seconds to the first row, seconds in all) of an uninterrupted run."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env)
    first = None
    while proc.poll() is None:
        if first is None and _lines(path) >= 2:
            first = time.perf_counter() - t0
        time.sleep(0.02)
    assert proc.returncode == 0
    total = time.perf_counter() - t0
    return first or total, total


def _complete_rows(path) -> tuple[dict, dict]:
    """({run: row index}, columns) of runs.csv after the repair --resume does."""
    experiment.repair_runs(path)
    cols = experiment.read_runs(path)
    return {int(r): i for i, r in enumerate(cols.get("run", []))}, cols


def _kill_at_random_moment(cmd, env, path, rng, startup_s, row_s) -> dict:
    """Start the study and kill it (SIGKILL or SIGTERM) at a random moment: during start-up
    and the first flight, or a random time after its next row was written."""
    lines0 = _lines(path)
    proc = subprocess.Popen(cmd, env=env)
    t0 = time.perf_counter()
    during_startup = rng.uniform() < 0.4
    delay = rng.uniform(0.2, startup_s) if during_startup else rng.uniform(0.0, row_s)
    armed = during_startup
    while proc.poll() is None:
        if not armed and _lines(path) > max(lines0, 1):
            armed, t0 = True, time.perf_counter()
        if armed and time.perf_counter() - t0 >= delay:
            proc.send_signal(signal.SIGKILL if rng.uniform() < 0.5 else signal.SIGTERM)
            proc.wait()
            return {"killed": True, "startup": during_startup}
        time.sleep(0.01)
    return {"killed": False, "startup": during_startup}


@pytest.mark.slow  # KILLS + ~3 fresh interpreters (compiles cached on disk): ~1-2 min (CI)
def test_a_study_killed_at_random_moments_resumes_to_the_same_runs(world_file, tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    env |= {"JAX_COMPILATION_CACHE_DIR": str(tmp_path / "xla-cache"),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1"}  # fmt: skip
    ref_out, out = tmp_path / "ref", tmp_path / "killed"
    subprocess.run(_command(world_file, ref_out, False), env=env, check=True)  # fills the cache
    (ref_out / "runs.csv").unlink()
    first, total = _run_timed(_command(world_file, ref_out, False), env, ref_out / "runs.csv")
    row_s = (total - first) / (RUNS - 1)
    reference = (ref_out / "runs.csv").read_bytes()
    ref_cols = experiment.read_runs(ref_out / "runs.csv")

    rng = np.random.default_rng(20)
    path = out / "runs.csv"
    record = {
        "attempts": 0,
        "kills": 0,
        "kills_during_startup": 0,
        "rows_after_each": [],
        "torn_last_lines": 0,
        "startup_s": round(first, 1),
        "row_s": round(row_s, 2),
    }
    while record["kills"] < KILLS:
        record["attempts"] += 1
        cmd = _command(world_file, out, path.exists())
        outcome = _kill_at_random_moment(cmd, env, path, rng, first, row_s)
        record["kills"] += outcome["killed"]
        record["kills_during_startup"] += outcome["killed"] and outcome["startup"]
        if _lines(path) and not path.read_bytes().endswith(b"\n"):
            record["torn_last_lines"] += 1
        rows, cols = _complete_rows(path) if path.exists() else ({}, {})
        record["rows_after_each"].append(len(rows))
        for run, i in rows.items():  # every row kept is the uninterrupted run's
            for name in experiment.RUN_FIELDS:
                a, b = cols[name][i], ref_cols[name][run]
                assert a == b or (a != a and b != b), (run, name)
        if len(rows) == RUNS:  # every flight done: start over, so every kill interrupts work
            path.unlink()
    done = subprocess.run(_command(world_file, out, True), env=env, capture_output=True)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    assert path.read_bytes() == reference
    summary = json.loads((out / "summary.json").read_text())
    ref_summary = json.loads((ref_out / "summary.json").read_text())
    for s in (summary, ref_summary):
        s.pop("timing_s", None), s.pop("devices", None)
    assert summary == ref_summary
    assert max(record["rows_after_each"]) > 0  # kills interrupted flights, not only start-ups
    print(json.dumps(record))
    if os.environ.get("GOFLOCK_FAULTS_JSON"):
        with open(os.environ["GOFLOCK_FAULTS_JSON"], "w") as f:
            json.dump(record | {"runs": RUNS, "chunk": 1, "identical": True}, f, indent=2)
