"""Physics fields varied in one compiled study (`goflock run --vary / --randomize`, the
`variation` module): a grid point's rows equal the rows of a study with that value set, bit
for bit; four values compile once; randomised values are seeded, recorded, in range and the
same across chunking and resume; bad input is a clear error before any compile; the sweep-file
keys; the robustness page generator on a tiny real run.

Every study here flies the conftest's tiny world (3 drones, known map, 2.5 s flights) in
chunks of 4 scenarios on one device, so the whole module shares one compiled program."""

import csv
import dataclasses
import json
import zlib

import jax
import numpy as np
import pytest
from scipy import stats

from goflock_jax import cli, experiment

TINY = ["--set", "t_max=2.5", "--set", "n_neighbours=2", "--set", "grid_cell=1.0",
        "--set", "path_steps=24", "--quiet", "--devices", "1", "--chunk", "4"]  # fmt: skip
FOUR = (0.0, 0.25, 0.5, 1.0)


class ChunkRunnerCompiles:
    """Counts XLA compilations of the study's chunk runner (jax.monitoring's compile event,
    whose fun_name names the jitted function: `parallel._compiled_chunk_runner`'s run_local)."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.count = 0
        jax.monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, fun_name=None, **kwargs):
        if event == self.EVENT and fun_name == "jit(run_local)":
            self.count += 1

    def close(self):
        jax.monitoring.unregister_event_duration_listener(self._listen)


def study(world_file, runs=2, extra=()):
    """The Study of `goflock run` on the tiny world with TINY and ``extra`` arguments."""
    args = cli.build_parser().parse_args(
        ["run", "--world", str(world_file), "--runs", str(runs), *TINY, *extra]
    )
    return dataclasses.replace(cli.study_from_args(args), chunk=4)


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def swept(world_file, tmp_path_factory):
    """A sensitivity sweep of four pos_noise_std values (2 runs each: two chunks of 4), with
    the chunk runner's compilations counted (this module's first flight: nothing compiled)."""
    out = tmp_path_factory.mktemp("swept")
    counter = ChunkRunnerCompiles()
    try:
        s = study(world_file, extra=["--vary", "pos_noise_std=" + ",".join(map(str, FOUR))])
        experiment.run_study(s, out, progress=False)
    finally:
        counter.close()
    return out, counter.count


def test_a_sensitivity_sweep_of_four_values_compiles_once(swept):
    out, compiles = swept
    assert compiles == 1
    got = rows(out / "runs.csv")
    assert [(r["pos_noise_std"], r["run"]) for r in got] == [
        (v, r) for v in ("0", "0.25", "0.5", "1") for r in ("0", "1")]  # fmt: skip
    assert len({r["min_interagent"] for r in got}) > 2  # the values were flown


def test_vary_rows_equal_separate_set_rows_bit_for_bit(swept, world_file, tmp_path):
    out, _ = swept
    varied = rows(out / "runs.csv")
    counter = None
    try:
        # a set std of 0 draws no pose noise: its own program (Config.noise_draws), compiled
        # before the count; the varied study drew it in every row, and 0 · N(0, 1) is exact
        for value in ("0", "0.5", "1"):
            s = study(world_file, extra=["--set", f"pos_noise_std={value}"])
            experiment.run_study(s, tmp_path / value, progress=False)
            alone = rows(tmp_path / value / "runs.csv")
            mine = [{k: v for k, v in r.items() if k != "pos_noise_std"}
                    for r in varied if r["pos_noise_std"] == value]  # fmt: skip
            assert mine == alone, value
            counter = counter or ChunkRunnerCompiles()
    finally:
        if counter is not None:
            counter.close()
    assert counter.count == 0  # another value set: the same program
    summary = json.loads((out / "summary.json").read_text())
    assert [k for k in summary if "@" in k] == [f"goflock@pos_noise_std={v}" for v in
                                                ("0", "0.25", "0.5", "1")]  # fmt: skip
    alone = json.loads((tmp_path / "0.5" / "summary.json").read_text())["goflock"]
    assert summary["goflock@pos_noise_std=0.5"] == alone
    recorded = json.loads((out / "study.json").read_text())
    assert recorded["vary"] == {"pos_noise_std": list(FOUR)}
    assert "pos_noise_std" not in recorded["physics"]


def test_the_command_line_vary_equals_its_set_runs(world_file, tmp_path, capsys):
    """`goflock run --vary F=a,b` against `--set F=a` and `--set F=b`, end to end."""
    base = ["run", "--world", str(world_file), "--runs", "4", *TINY]
    assert cli.main(base + ["--vary", "vel_noise_std=0,0.3", "--out", str(tmp_path / "v")]) == 0
    assert "goflock@vel_noise_std=0.3" in capsys.readouterr().out
    varied = rows(tmp_path / "v" / "runs.csv")
    assert list(varied[0])[-1] == "vel_noise_std"
    # Interrupted in the second chunk (the second value's runs 1-3 missing): --resume flies
    # only those, the same rows.
    lines = (tmp_path / "v" / "runs.csv").read_text().splitlines(keepends=True)
    (tmp_path / "v" / "runs.csv").write_text("".join(lines[:-3]))
    assert cli.main(base + ["--vary", "vel_noise_std=0,0.3", "--out", str(tmp_path / "v"),
                            "--resume"]) == 0  # fmt: skip
    assert rows(tmp_path / "v" / "runs.csv") == varied
    for value in ("0", "0.3"):
        single = ["--set", f"vel_noise_std={value}", "--out", str(tmp_path / value)]
        assert cli.main(base + single) == 0
        mine = [r for r in varied if r["vel_noise_std"] == value]
        assert [{k: v for k, v in r.items() if k != "vel_noise_std"} for r in mine] == rows(
            tmp_path / value / "runs.csv"
        )


def draws(seed, runs, name, lo, hi):
    """The documented draw, written out: uniform on [lo, hi] from SeedSequence([seed, run,
    crc32(name)]), as float32 text."""
    out = []
    for r in runs:
        u = np.random.default_rng(np.random.SeedSequence([seed, r, zlib.crc32(name.encode())]))
        out.append(np.format_float_positional(np.float32(lo + (hi - lo) * u.random()), trim="-"))
    return out


def test_randomize_is_seeded_recorded_in_range_and_the_same_over_chunking_and_resume(
    world_file, tmp_path
):
    extra = ["--randomize", "max_accel=2:8", "--seed", "3"]
    full = tmp_path / "full"
    experiment.run_study(study(world_file, runs=4, extra=extra), full, progress=False)
    got = rows(full / "runs.csv")
    values = [r["max_accel"] for r in got]
    assert values == draws(3, range(4), "max_accel", 2.0, 8.0)
    assert all(2.0 <= float(v) <= 8.0 for v in values) and len(set(values)) == 4
    assert json.loads((full / "study.json").read_text())["randomize"] == {"max_accel": [2, 8]}
    # Two runs first (one padded chunk), then resumed to four: runs 2, 3 fly in another chunk
    # position, and run 3 is cut off mid-write and flown again.
    part = tmp_path / "part"
    experiment.run_study(study(world_file, runs=2, extra=extra), part, progress=False)
    experiment.run_study(study(world_file, runs=4, extra=extra), part, resume=True, progress=False)
    text = (part / "runs.csv").read_text()
    (part / "runs.csv").write_text(text[: text.rstrip("\n").rfind("\n") + 10])  # a torn row
    experiment.run_study(study(world_file, runs=4, extra=extra), part, resume=True, progress=False)
    assert rows(part / "runs.csv") == got
    # The recorded value is the value flown: run 1 with it set gives the same row.
    alone = tmp_path / "alone"
    s = study(world_file, runs=2, extra=["--seed", "3", "--set", f"max_accel={values[1]}"])
    experiment.run_study(s, alone, progress=False)
    row = {k: v for k, v in got[1].items() if k != "max_accel"}
    assert rows(alone / "runs.csv")[1] == row


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--vary", "bogus=1,2"], "unknown field 'bogus'; Physics fields: ["),
        (["--vary", "t_max=1,2"], "Config.t_max is static"),
        (["--vary", "grid_cell=1,2"], "Config.planner.grid_cell is static"),
        (["--vary", "tau=1,2"], "Params.tau is a gain"),
        (["--vary", "pos_noise_std=0,-1"],
         "vary pos_noise_std: Physics.pos_noise_std = -1 is outside the allowed range [0, inf)"),
        (["--vary", "heading_gain=0.5,1.5"], "outside the allowed range (0, 1]"),
        (["--vary", "pos_noise_std"], "--vary 'pos_noise_std': expected FIELD=v1,v2,..."),
        (["--vary", "pos_noise_std="], "expected FIELD=v1,v2,..."),
        (["--vary", "pos_noise_std=0,x"], "vary pos_noise_std: 'x' is not a number"),
        (["--vary", "pos_noise_std=0.5,0.5"], "a value is given twice"),
        (["--vary", "pos_noise_std=0", "--vary", "pos_noise_std=1"], "given twice"),
        (["--vary", "pos_noise_std=0,1", "--set", "pos_noise_std=0.2"], "also varied"),
        (["--vary", "max_accel=1,2", "--randomize", "max_accel=1:2"], "also randomised"),
        (["--randomize", "max_accel=8:2"], "randomize max_accel: lo = 8 is above hi = 2"),
        (["--randomize", "max_accel=0:2"],
         "Physics.max_accel = 0 is outside the allowed range (0, inf)"),
        (["--randomize", "max_accel=2"], "--randomize 'max_accel=2': expected FIELD=lo:hi"),
        (["--randomize", "max_accel=1:2:3"], "expected FIELD=lo:hi"),
        (["--set", "collision_response=contact", "--vary", "drone_radius=0.1,0.3"],
         "at drone_radius=0.3: Physics.drone_radius = 0.3 must be below Config.collision_radius"),
    ],
)  # fmt: skip
def test_bad_vary_and_randomize_are_clear_errors(world_file, tmp_path, capsys, extra, message):
    counter = ChunkRunnerCompiles()
    try:
        argv = ["run", "--world", str(world_file), "--runs", "1", "--out", str(tmp_path), *TINY]
        assert cli.main(argv + extra) == 2
    finally:
        counter.close()
    assert message in capsys.readouterr().err
    assert counter.count == 0  # before any compile
    assert not (tmp_path / "runs.csv").exists()


def test_the_python_api_checks_too(world_file, tmp_path):
    s = dataclasses.replace(study(world_file), vary={"pos_noise_std": [0.0, 2e39]})
    with pytest.raises(ValueError, match=r"Physics.pos_noise_std = 2e\+39 is outside"):
        experiment.run_study(s, tmp_path, progress=False)
    s = dataclasses.replace(study(world_file), randomize={"siphon_gain": (1.0,)})
    with pytest.raises(ValueError, match="randomize siphon_gain: expected two bounds"):
        experiment.run_study(s, tmp_path, progress=False)


def test_a_resumed_study_must_vary_the_same(world_file, tmp_path):
    out = tmp_path / "s"
    experiment.run_study(
        study(world_file, extra=["--vary", "pos_noise_std=0,0.5"]), out, progress=False
    )
    other = study(world_file, extra=["--vary", "pos_noise_std=0,0.25"])
    with pytest.raises(ValueError, match="describes a different study"):
        experiment.run_study(other, out, resume=True, progress=False)
    plain = study(world_file, extra=["--set", "pos_noise_std=0"])
    with pytest.raises(ValueError, match="describes a different study"):
        experiment.run_study(plain, out, resume=True, progress=False)


SWEEP = """
runs = 2
seed = 0
chunk = 4
cross = [["tiny"], ["pos_noise_std", "vel_noise_std", "noise_at_accel"]]
[parts.tiny]
worlds = ["{world}"]
controllers = ["goflock"]
settings = {{ t_max = 2.5, n_neighbours = 2, grid_cell = 1.0, path_steps = 24 }}
[parts.pos_noise_std]
vary = {{ pos_noise_std = [0.0, 1.0] }}
[parts.vel_noise_std]
vary = {{ vel_noise_std = [0.0, 0.3] }}
[parts.noise_at_accel]
vary = {{ pos_noise_std = [0.0, 1.0] }}
settings = {{ max_accel = 5.0 }}
"""


def test_sweep_cells_vary_and_bad_keys_are_errors(world_file, tmp_path):
    from goflock_jax.studies.sweep import load_sweep

    path = tmp_path / "s.toml"
    path.write_text(SWEEP.format(world=world_file))
    sweep = load_sweep(path)
    assert list(sweep.cells) == [  # cross
        "tiny/pos_noise_std",
        "tiny/vel_noise_std",
        "tiny/noise_at_accel",
    ]
    s = sweep.cells["tiny/pos_noise_std"].study
    assert s.vary == {"pos_noise_std": (0.0, 1.0)} and s.chunk == 4 and not s.randomize
    path.write_text(SWEEP.format(world=world_file).replace('[["tiny"], ', '["tiny", '))
    with pytest.raises(ValueError, match="cross = .* must be a list of lists of part names"):
        load_sweep(path)
    path.write_text(SWEEP.format(world=world_file).replace('"noise_at_accel"]]', '"wind"]]'))
    with pytest.raises(ValueError, match="cells.tiny/wind: parts: unknown part 'wind'"):
        load_sweep(path)
    path.write_text(SWEEP.format(world=world_file) + "randomize = { max_accel = [9, 3] }\n")
    with pytest.raises(ValueError, match=r"cells.tiny/noise_at_accel: randomize max_accel: lo"):
        load_sweep(path)
    path.write_text(SWEEP.format(world=world_file).replace("[0.0, 0.3]", "[0.0, -0.3]"))
    with pytest.raises(ValueError, match=r"vel_noise_std: Physics.vel_noise_std = -0.3"):
        load_sweep(path)
    path.write_text(SWEEP.format(world=world_file).replace("vel_noise_std = [", "tau = ["))
    with pytest.raises(ValueError, match=r"cells.tiny/vel_noise_std: vary tau: Params.tau"):
        load_sweep(path)


def test_the_robustness_page_of_a_tiny_sweep(world_file, tmp_path):
    """A sweep of three cells (`studies.sweep.run_sweep`), then the page: its counts and
    Wilson intervals against runs.csv and SciPy, a figure per factor, the cell that fixes
    another Physics field as its own factor, and the page rebuilt from its data file alone."""
    from goflock_jax.studies import robustness
    from goflock_jax.studies.sweep import load_sweep, run_sweep

    path = tmp_path / "s.toml"
    path.write_text(SWEEP.format(world=world_file))
    results = tmp_path / "results"
    sweep = load_sweep(path)
    cells = {  # on one device, as the rest of this module (one compiled program)
        k: dataclasses.replace(c, study=dataclasses.replace(c.study, devices=1))
        for k, c in sweep.cells.items()
    }
    run_sweep(dataclasses.replace(sweep, cells=cells), results, progress=False, command="test")
    docs = tmp_path / "docs"
    page = docs / "robustness.md"
    robustness.write(results, path, page)
    text = page.read_text()
    data = json.loads((docs / "robustness" / "data.json").read_text())
    cases = (
        ("pos_noise_std", "pos_noise_std", "pos_noise_std", ("0", "1")),
        ("vel_noise_std", "vel_noise_std", "vel_noise_std", ("0", "0.3")),
        ("noise_at_accel", "pos_noise_std", "pos_noise_std @ max_accel=5", ("0", "1")),
    )
    for cell, field, factor, values in cases:
        assert (docs / "robustness" / f"{factor.replace(' @ ', '@')}.png").stat().st_size > 5_000
        got = rows(results / f"tiny/{cell}" / "runs.csv")
        for value in values:
            mine = [r for r in got if r[field] == value]
            k, n = sum(r["success"] == "True" for r in mine), len(mine)
            point = data["points"][f"tiny.json|{factor}|goflock|{value}"]
            assert (point["n"], point["successes"]) == (n, k)
            ci = stats.binomtest(k, n).proportion_ci(method="wilson")
            assert point["success_ci"] == pytest.approx([ci.low, ci.high], abs=1e-4)  # z = 1.96
            cs = np.array([float(r["CS"]) for r in mine])
            assert point["CS"]["mean"] == pytest.approx(cs.mean())
    assert "2 runs per point" in text and "## vel_noise_std (m/s)" in text
    assert "## pos_noise_std (m)\n" in text and "## pos_noise_std (m) @ max_accel=5\n" in text
    robustness.write(None, path, page)  # from the data file alone
    assert page.read_text() == text


def test_the_committed_robustness_page_is_its_data_files_page(tmp_path):
    """docs/robustness.md is what the generator makes of docs/robustness/data.json."""
    import shutil
    from pathlib import Path

    from goflock_jax.studies import robustness

    docs = Path(__file__).resolve().parents[1] / "docs"
    (tmp_path / "robustness").mkdir()
    shutil.copyfile(docs / "robustness" / "data.json", tmp_path / "robustness" / "data.json")
    shutil.copyfile(docs / robustness.NOTES_FILE, tmp_path / robustness.NOTES_FILE)
    robustness.write(None, "unused.toml", tmp_path / "robustness.md", figures=False)
    assert (tmp_path / "robustness.md").read_text() == (docs / "robustness.md").read_text()


def test_replay_of_a_varied_study_is_a_clear_error(swept):
    from goflock_jax import replay

    with pytest.raises(ValueError, match="the study's vary = .*replay flies one physical model"):
        replay.load_study(swept[0])
