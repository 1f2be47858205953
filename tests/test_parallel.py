"""Scale-out: 1 vs 2 local devices, and two processes on localhost, give the same runs.csv."""

import os
import socket
import subprocess
import sys

import jax
import pytest

from goflock_jax import cli
from goflock_jax import world as world_lib

TINY = ["--set", "t_max=3", "--set", "n_neighbours=2", "--set", "grid_cell=1.0",
        "--set", "path_steps=24", "--quiet", "--runs", "5", "--chunk", "4"]  # fmt: skip


@pytest.fixture(scope="module")
def world_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("worlds")
    paths = []
    for i, dy in enumerate((0.3, -0.6)):
        w = world_lib.make_world(
            boxes=[{"center": [12.0, dy, 0.0], "size": [1.0, 4.0, 100.0], "yaw": 0.1 * i}],
            bounds=[[0.0, -8.0, 0.0], [24.0, 8.0, 6.0]],
            starts=[[3.0, -2.0, 3.0], [3.0, 1.0, 3.0], [5.5, 0.0, 3.0]],
            goal=[21.0, 0.0, 3.0],
        )
        paths.append(folder / f"w{i}.json")
        world_lib.save_world(w, paths[-1])
    return [str(p) for p in paths]


@pytest.fixture(scope="module")
def one_device_csv(world_files, tmp_path_factory):
    out = tmp_path_factory.mktemp("one")
    args = ["run", "--world", *world_files, "--out", str(out), "--devices", "1"]
    assert cli.main(args + TINY + ["--set", "pos_noise_std=0.1"]) == 0
    return (out / "runs.csv").read_text()


@pytest.mark.skipif(len(jax.local_devices()) < 2, reason="needs 2 host devices")
def test_two_devices_equal_one(world_files, one_device_csv, tmp_path):
    args = ["run", "--world", *world_files, "--out", str(tmp_path), "--devices", "2"]
    assert cli.main(args + TINY + ["--set", "pos_noise_std=0.1"]) == 0
    assert (tmp_path / "runs.csv").read_text() == one_device_csv


def test_too_many_devices_is_a_clear_error(world_files, tmp_path, capsys):
    args = ["run", "--world", *world_files, "--out", str(tmp_path), "--devices", "99"]
    assert cli.main(args + TINY) == 2
    assert "--devices 99" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # two fresh interpreters compile the rollout again (~1-2 min on 2 cores)
def test_two_processes_equal_one(world_files, one_device_csv, tmp_path):
    port = _free_port()
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1")
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "goflock_jax.cli",
                "run",
                "--world",
                *world_files,
                "--out",
                str(tmp_path),
                *TINY,
                "--set",
                "pos_noise_std=0.1",
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )  # fmt: skip
        for i in range(2)
    ]
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    assert (tmp_path / "part-1" / "runs.csv").exists()
    assert (tmp_path / "runs.csv").read_text() == one_device_csv
    assert "goflock" in outputs[0]  # process 0 prints the table
