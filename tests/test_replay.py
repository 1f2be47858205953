"""`goflock replay` and `goflock run --video`: the replay is the study's flight (metrics equal
to its runs.csv row, known map and depth perception), videos decode with the right frame count
and size, Rerun recordings read back with Rerun's own reader, and a missing extra is named."""

import json
import math
import sys

import numpy as np
import pytest

from goflock_jax import cli, experiment, geometry, replay, video
from goflock_jax.params import make_config, make_params
from goflock_jax.physics import make_physics
from goflock_jax.raycast_depth import Camera

pytest.importorskip("imageio_ffmpeg")
pytest.importorskip("rerun")
# imageio-ffmpeg starts ffmpeg with subprocess (fork and exec at once)
pytestmark = pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")

# Noise makes every run of the one world file a different flight.
TINY = ["--set", "t_max=4", "--set", "n_neighbours=2", "--set", "grid_cell=1.0",
        "--set", "path_steps=24", "--set", "pos_noise_std=0.3", "--set", "vel_noise_std=0.2",
        "--quiet"]  # fmt: skip
DEPTH_CFG = make_config(
    perception="depth", camera=Camera(width=16, height=12), map_shape=(24, 24, 8),
    grid_shape=(48, 32, 12), t_max=2.0, n_neighbours=2, path_steps=24,
)  # fmt: skip
DEPTH_PHYSICS = make_physics(pos_noise_std=0.2, vel_noise_std=0.2)


@pytest.fixture(scope="module")
def known_study(world_file, tmp_path_factory):
    """3 runs in chunks of 2 (run 2 is in a padded chunk), with the first run's video."""
    out = tmp_path_factory.mktemp("known")
    args = ["run", "--world", str(world_file), "--runs", "3", "--chunk", "2", "--out", str(out)]
    assert cli.main(args + TINY + ["--video", "1"]) == 0
    return out


@pytest.fixture(scope="module")
def depth_study(world_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("depth")
    study = experiment.Study(
        params=make_params(), cfg=DEPTH_CFG, scenario=None, world_files=(str(world_file),),
        runs=2, chunk=2, seed=5, physics=DEPTH_PHYSICS,
    )  # fmt: skip
    experiment.run_study(study, out, progress=False)
    return out


def csv_row(folder, run):
    cols = experiment.read_runs(folder / "runs.csv")
    i = list(cols["run"]).index(run)
    return {k: cols[k][i].item() for k in experiment.RUN_FIELDS}


def replayed_metrics(folder, run, tmp_path):
    path = tmp_path / f"m{run}.json"
    assert cli.main(["replay", str(folder), "--run", str(run), "--metrics", str(path)]) == 0
    return json.loads(path.read_text())


@pytest.mark.parametrize("run", [1, 2])
def test_metrics_equal_the_runs_csv_row_known_map(known_study, tmp_path, run):
    got = replayed_metrics(known_study, run, tmp_path)
    assert got == csv_row(known_study, run)


def test_metrics_equal_the_runs_csv_row_depth(depth_study, tmp_path):
    rows = [csv_row(depth_study, r) for r in (0, 1)]
    assert rows[0]["D"] != rows[1]["D"]  # two different flights
    assert replayed_metrics(depth_study, 1, tmp_path) == rows[1]


def test_detail_loop_is_the_flight_and_its_images_show_the_world(depth_study):
    """The period-by-period loop reproduces the rollout's positions and w1 bit for bit; every
    valid depth pixel, back-projected in NumPy from the logged camera pose, lies on an
    obstacle surface (NumPy signed distance)."""
    flight = replay.refly(depth_study, 0)
    det = replay.detail(flight)
    period = flight.cfg.perception_period
    np.testing.assert_array_equal(det.pos, flight.pos)
    np.testing.assert_array_equal(det.w1, flight.w1[::period])
    cam = DEPTH_CFG.camera
    u = ((np.arange(cam.width) + 0.5) / cam.width * 2 - 1) * cam.tan_half_h
    v = ((np.arange(cam.height) + 0.5) / cam.height * 2 - 1) * cam.tan_half_v
    rays = np.stack(np.broadcast_arrays(1.0, -u[None, :], -v[:, None]), axis=-1)  # x = 1
    n_valid = 0
    for k in range(len(det.period_time)):
        for i in range(flight.pos.shape[1]):
            z = det.depth[k, i]
            ok = np.isfinite(z)
            pts = det.camera_pos[k, i] + (z[ok, None] * rays[ok]) @ det.camera_rot[k, i].T
            sd = geometry.np_signed_distance(flight.world, pts)
            assert np.all(np.abs(sd) < 2e-3), np.abs(sd).max()
            n_valid += int(ok.sum())
    assert n_valid > 100  # the wall is in view


def decode(path):
    import imageio.v3 as iio

    return np.stack(list(iio.imiter(path)))[..., :3]


def check_video(frames, duration, fps):
    assert abs(len(frames) - duration * fps) <= 1
    assert frames.shape[1] >= 360 and frames.shape[2] >= 640
    # The left half below the overlay is the top view: only drones, trails and w1 change it.
    top = frames[:, 60:, : frames.shape[2] // 2].astype(np.int32)
    assert np.mean(np.abs(top[-1] - top[0]) > 30) > 1e-4
    assert np.mean(np.abs(top[len(top) // 2] - top[0]) > 30) > 1e-4


def test_video_mp4_and_gif(known_study, tmp_path):
    duration = csv_row(known_study, 1)["duration"]
    mp4, gif = tmp_path / "r1.mp4", tmp_path / "r1.gif"
    base = ["replay", str(known_study), "--run", "1"]
    assert cli.main(base + ["--video", str(mp4)]) == 0
    check_video(decode(mp4), duration, 15)
    assert cli.main(base + ["--video", str(gif), "--fps", "6"]) == 0
    check_video(decode(gif), duration, 6)


def test_run_video_is_the_replayed_flight(known_study, tmp_path):
    """`goflock run --video 1` wrote run 0's video; replaying run 0 gives the same frames."""
    mp4 = tmp_path / "r0.mp4"
    assert cli.main(["replay", str(known_study), "--run", "0", "--video", str(mp4)]) == 0
    study_video = decode(known_study / "video-goflock-run-0.mp4")
    check_video(study_video, csv_row(known_study, 0)["duration"], 15)
    np.testing.assert_array_equal(study_video, decode(mp4))
    assert not (known_study / "video-goflock-run-1.mp4").exists()


def test_frame_times_are_real_time():
    np.testing.assert_allclose(video.frame_times(2.0, 15), np.arange(31) / 15)
    assert len(video.frame_times(1.99, 15)) == 30


def read_recording(path):
    import rerun.chunk as rc

    chunks = list(rc.RrdReader(path).store().stream())
    by_entity = {}
    for ch in chunks:
        by_entity.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    return by_entity


def times_of(batches):
    t = [
        np.asarray(b.column("sim_time").cast("int64"))
        for b in batches
        if "sim_time" in b.schema.names
    ]
    return np.unique(np.concatenate(t)) if t else np.zeros(0, np.int64)


def test_recording_reads_back_with_rerun(depth_study, tmp_path):
    path = tmp_path / "r.rrd"
    assert cli.main(["replay", str(depth_study), "--run", "1", "--rerun", str(path)]) == 0
    rec = read_recording(path)
    m = 3
    cfg = DEPTH_CFG
    entities = {"/world/obstacles/boxes", "/world/goal", "/world/drones", "/world/trails",
                "/world/v_cmd", "/world/path", "/metrics/D", "/metrics/CS"}  # fmt: skip
    entities |= {f"/world/w{j}" for j in range(1, 5)}
    for i in range(m):
        entities |= {f"/world/drone_{i}/camera", f"/world/drone_{i}/camera/depth",
                     f"/world/drone_{i}/map"}  # fmt: skip
    assert entities <= set(rec), entities - set(rec)
    # One time point per navigation tick, at the end of each tick (ns).
    n_ticks = int(round(csv_row(depth_study, 1)["duration"] * cfg.nav_hz))
    ticks = times_of(rec["/world/drones"])
    np.testing.assert_allclose(ticks, (np.arange(n_ticks) + 1) / cfg.nav_hz * 1e9, atol=2)
    np.testing.assert_array_equal(times_of(rec["/metrics/D"]), ticks)
    n_periods = math.ceil(n_ticks / cfg.perception_period)
    assert len(times_of(rec["/world/drone_0/camera/depth"])) == n_periods
    assert len(times_of(rec["/world/w1"])) == n_periods
    formats = [f for b in rec["/world/drone_2/camera/depth"]
               for f in b.column("DepthImage:format").to_pylist()]  # fmt: skip
    assert len(formats) == n_periods
    for f in formats:
        assert (f[0]["width"], f[0]["height"]) == (cfg.camera.width, cfg.camera.height)
    positions = [
        p for b in rec["/world/drones"] for p in b.column("Points3D:positions").to_pylist()
    ]
    assert {len(p) for p in positions} == {m}


def test_known_map_recording_has_no_cameras(known_study, tmp_path):
    path = tmp_path / "k.rrd"
    assert cli.main(["replay", str(known_study), "--run", "0", "--rerun", str(path)]) == 0
    rec = read_recording(path)
    assert "/world/path" in rec and "/world/w4" in rec
    assert not [e for e in rec if "camera" in e]


@pytest.mark.parametrize(
    "flag,module", [("--video", "imageio"), ("--video", "imageio_ffmpeg"), ("--rerun", "rerun")]
)
def test_missing_extra_is_named(known_study, tmp_path, monkeypatch, capsys, flag, module):
    monkeypatch.setitem(sys.modules, module, None)  # import raises ImportError
    target = tmp_path / ("x.rrd" if flag == "--rerun" else "x.mp4")
    assert cli.main(["replay", str(known_study), "--run", "0", flag, str(target)]) == 2
    err = capsys.readouterr().err
    assert "goflock_jax[viz]" in err and module in err
    assert not target.exists()


def test_run_video_without_extra_fails_before_running(world_file, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "imageio", None)
    out = tmp_path / "s"
    args = ["run", "--world", str(world_file), "--runs", "1", "--out", str(out), "--video", "1"]
    assert cli.main(args + TINY) == 2
    assert "goflock_jax[viz]" in capsys.readouterr().err
    assert not (out / "runs.csv").exists()


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--run", "3", "--metrics", "m.json"], "--run 3 must be an integer in [0, 2]"),
        (["--run", "0", "--controller", "baseline", "--metrics", "m.json"], "the study ran"),
        (["--run", "0"], "nothing to write"),
        (["--run", "0", "--video", "x.avi"], "must end in one of"),
        (["--run", "0", "--video", "x.mp4", "--fps", "0"], "--fps 0.0 must be"),
        (["--run", "0", "--rerun", "x.txt"], "must end in .rrd"),
    ],
)
def test_replay_errors(known_study, capsys, extra, message):
    assert cli.main(["replay", str(known_study)] + extra) == 2
    assert message in capsys.readouterr().err


def test_replay_needs_a_study_folder(tmp_path, capsys):
    assert cli.main(["replay", str(tmp_path), "--run", "0", "--metrics", "m.json"]) == 2
    assert "no study.json" in capsys.readouterr().err


def test_study_figure_side_view(known_study, monkeypatch, tmp_path):
    """The figure's second row: each drone's altitude (its z) over the distance it has
    travelled, which is at least the straight distance from its start."""
    from goflock_jax import plots

    figures = []
    monkeypatch.setattr(plots.plt, "close", figures.append)
    flight = replay.refly(known_study, 0)
    active = np.ones(len(flight.pos), bool)
    runs = {("goflock", 0): {"pos": flight.pos, "vel": flight.vel, "active": active,
                             "world": flight.world_dict}}  # fmt: skip
    plots.study_figure(flight.study, runs, tmp_path / "f.png")
    side = figures[0].axes[1]
    assert side.get_ylabel() == "altitude z (m)"
    starts = np.asarray(flight.world_dict["starts"])
    lines = side.get_lines()
    assert len(lines) == flight.pos.shape[1]
    for i, line in enumerate(lines):
        x, z = line.get_xdata(), line.get_ydata()
        np.testing.assert_array_equal(z[1:], flight.pos[:, i, 2])
        assert x[0] == 0 and np.all(np.diff(x) >= 0)
        straight = np.linalg.norm(flight.pos[-1, i] - starts[i])
        assert x[-1] >= straight - 1e-6 and x[-1] > 1.0
