"""Every public entry point checks its concrete inputs with the command line's messages before
anything is traced; no silent clamp; nested settings through dotted --set; a metric a run
cannot have is written as empty / n/a, never as a placeholder number."""

import csv
import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import checks, cli, experiment, sim, tune, tune_objective
from goflock_jax import world as world_lib
from goflock_jax.params import Config, make_config, make_params, with_settings
from goflock_jax.types import Params, replace

CFG = make_config(grid_shape=(24, 16, 6), grid_cell=1.0, t_max=2.0, n_neighbours=2, path_steps=24)
DEPTH = with_settings(CFG, perception="depth", map_shape=(16, 16, 6))
KEY = jax.random.PRNGKey(0)
TINY = ["--set", "t_max=2", "--set", "grid_cell=1.0", "--set", "path_steps=24", "--quiet"]


def world(starts=((3.0, -2.0, 3.0), (3.0, 1.0, 3.0), (5.5, 0.0, 3.0)), boxes=True):
    box = [{"center": [12.0, 0.3, 0.0], "size": [1.0, 4.0, 100.0], "yaw": 0.0}]
    return world_lib.make_world(
        boxes=box if boxes else [], bounds=[[0.0, -8.0, 0.0], [24.0, 8.0, 6.0]],
        starts=[list(s) for s in starts], goal=[21.0, 0.0, 3.0], capacity=(1, 0, 0),
    )  # fmt: skip


def moved(w, i, start):
    """``w`` with start i replaced (past make_world's own checks, as a library user may)."""
    return replace(w, starts=w.starts.at[i].set(jnp.asarray(start, w.starts.dtype)))


def raw_params(**over) -> Params:
    """Params built without make_params (what a library user may pass)."""
    values = {f.name: float(getattr(make_params(), f.name)) for f in dataclasses.fields(Params)}
    return Params(**{k: jnp.float32(v) for k, v in (values | over).items()})


@pytest.fixture
def never_traced(monkeypatch):
    """Fail if a rollout gets as far as building its initial state."""

    def boom(*args, **kwargs):
        raise AssertionError("traced before the inputs were checked")

    monkeypatch.setattr(sim, "_initial_carry", boom)


BAD_ROLLOUTS = [
    (dict(params=raw_params(tau=-1.0)), r"Params.tau = -1.0 is outside the allowed range"),
    (dict(params=raw_params(phi_o=float("nan"))), r"Params.phi_o"),
    (dict(params=raw_params(beta=4.0)), r"Params.beta .* smaller than tau"),
    (dict(cfg=with_settings(CFG, n_neighbours=3)), r"Config.n_neighbours = 3 must be in"),
    (dict(cfg=with_settings(CFG, nav_hz=-1.0)), r"Config.nav_hz"),
    (dict(world=moved(world(), 2, (12.0, 0.3, 3.0))), r"starts\[2\] .* overlaps an obstacle"),
    (dict(world=moved(world(), 2, (3.0, 1.0, float("inf")))),
     r"World.starts has non-finite values"),
    (dict(cfg=with_settings(CFG, grid_shape=(8, 8, 6))), r"does not cover world"),
    (dict(params=raw_params(delta=2.5), cfg=DEPTH),
     r"Params.delta = 2.5 m is more than Config.planner.inflate_max_cells = 2 cells"),
]  # fmt: skip


@pytest.mark.parametrize("fn", [sim.rollout, sim.rollout_scan])
@pytest.mark.parametrize("bad,message", BAD_ROLLOUTS)
def test_rollouts_refuse_bad_input_before_tracing(fn, bad, message, never_traced):
    args = dict(params=make_params(), cfg=CFG, world=world()) | bad
    with pytest.raises(ValueError, match=message):
        fn(args["params"], args["cfg"], args["world"], KEY)


@pytest.mark.parametrize("bad,message", BAD_ROLLOUTS)
def test_batch_rollout_refuses_bad_input_before_tracing(bad, message, never_traced):
    args = dict(params=make_params(), cfg=CFG, world=world()) | bad
    worlds = world_lib.stack_worlds([world(), args["world"]])
    keys = jax.random.split(KEY, 2)
    with pytest.raises(ValueError, match=r"(world\[1\]: )?" + message):
        sim.batch_rollout(args["params"], args["cfg"], worlds, keys)


def test_batch_rollout_shapes(never_traced):
    worlds = world_lib.stack_worlds([world(), world()])
    with pytest.raises(ValueError, match="keys has shape"):
        sim.batch_rollout(make_params(), CFG, worlds, jax.random.split(KEY, 3))
    with pytest.raises(ValueError, match="expected a batch of worlds"):
        sim.batch_rollout(make_params(), CFG, world(), jax.random.split(KEY, 1))
    with pytest.raises(ValueError, match="expected one world"):
        sim.rollout(make_params(), CFG, worlds, KEY)
    three = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 3), make_params())
    with pytest.raises(ValueError, match="batched_params"):
        sim.batch_rollout(three, CFG, worlds, jax.random.split(KEY, 2), batched_params=True)
    bad = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), make_params())
    bad = dataclasses.replace(bad, tau=jnp.array([3.0, -3.0]))
    with pytest.raises(ValueError, match="Params.tau"):
        sim.batch_rollout(bad, CFG, worlds, jax.random.split(KEY, 2), batched_params=True)


def test_traced_inputs_are_not_checked_but_concrete_ones_are():
    """Under jit the values are tracers: the checks skip them (no ConcretizationError), and
    a checked call gives the same result as the traced one."""
    w = world()
    traced = jax.jit(lambda p, w: sim.rollout(p, CFG, w, KEY))(make_params(), w)
    direct = sim.rollout(make_params(), CFG, w, KEY)
    np.testing.assert_array_equal(np.asarray(traced.pos), np.asarray(direct.pos))
    assert checks.is_concrete(make_params())
    assert not jax.jit(lambda p: jnp.float32(checks.is_concrete(p)))(make_params())


def test_delta_up_to_the_static_bound_is_accepted():
    checks.check_delta(make_params(delta=1.0), DEPTH)
    checks.check_delta(make_params(delta=2.0), DEPTH)  # 2 cells of 1 m
    with pytest.raises(ValueError, match="raise inflate_max_cells to at least 3"):
        checks.check_delta(make_params(delta=2.5), DEPTH)
    checks.check_delta(make_params(delta=50.0), CFG)  # the known map has no such bound


def test_delta_beyond_the_bound_is_a_cli_error(tmp_path, capsys):
    args = ["run", "--perception", "depth", "--set", "delta=1.5", "--out", str(tmp_path / "d")]
    assert cli.main(args + ["--quiet", "--runs", "1"]) == 2
    err = capsys.readouterr().err
    assert "Params.delta = 1.5" in err and "Config.planner.inflate_max_cells = 2" in err
    assert not (tmp_path / "d").exists()


def test_tuning_functions_check_their_gains():
    settings = tune.TuneSettings(n_scenarios=1, batch=1, steps=1, t_max=1.0)
    with pytest.raises(ValueError, match="Params.sigma_s"):
        tune.tune(settings, raw_params(sigma_s=0.0), progress=False)
    with pytest.raises(ValueError, match="Params.phi_g"):
        tune.evaluate_objective({"bad": raw_params(phi_g=-2.0)}, settings, 1, 1)
    with pytest.raises(ValueError, match="Params.tau"):
        tune.precompute_maps(raw_params(tau=0.0), CFG, None, None)


@pytest.mark.parametrize("zero", ["phi_n", "phi_o"])
def test_gain_space_accepts_zero_gains(zero):
    """φn = 0 and φo = 0 are allowed: they map to the smallest gain exp(z) reaches, the other
    gains round trip."""
    space = tune_objective.GainSpace(tune_objective.TUNABLE)
    params = make_params(**{zero: 0.0})
    z = np.asarray(space.from_params(params))
    assert np.all(np.isfinite(z))
    back = space.to_params(jnp.asarray(z), params)
    assert 0 < float(getattr(back, zero)) <= math.exp(-12) * 1.001
    for name in tune_objective.TUNABLE:
        if name != zero:
            want = float(getattr(params, name))
            assert float(getattr(back, name)) == pytest.approx(want, rel=1e-5), name


def test_dotted_set_reaches_nested_settings(tmp_path):
    args = cli.build_parser().parse_args(
        ["run", "--set", "camera.width=96", "--set", "camera.far=12", "--set", "t_max=5"]
    )
    study = cli.study_from_args(args)
    assert study.cfg.camera.width == 96 and study.cfg.camera.far == 12.0
    assert study.cfg.camera.height == Config().camera.height and study.cfg.t_max == 5.0
    toml = tmp_path / "c.toml"
    toml.write_text("[config.camera]\nheight = 30\nmax_primitives = 'none'\n")
    args = cli.build_parser().parse_args(["run", "--config", str(toml)])
    cam = cli.study_from_args(args).cfg.camera
    assert cam.height == 30 and cam.max_primitives is None
    json.dumps(study.describe())  # study.json can hold it


@pytest.mark.parametrize(
    "item,message",
    [
        ("camera=96", "Config.camera is a group of settings: set its fields as camera.FIELD"),
        ("camera.wdth=9", "unknown field camera.wdth; Camera fields"),
        ("camera.width=0", "Camera.width must be a positive integer"),
        ("camera.width=1.5", "Config.camera.width: cannot read '1.5' as int"),
        ("t_max.x=1", "Config.t_max is not a group"),
    ],
)
def test_dotted_set_errors(item, message, tmp_path, capsys):
    assert cli.main(["run", "--set", item, "--out", str(tmp_path / "o")]) == 2
    assert message in capsys.readouterr().err


def test_single_drone_and_empty_world_report_no_placeholder(tmp_path, capsys):
    """One drone has no inter-agent distance, a world without obstacles no obstacle distance:
    empty cells in runs.csv, n/a in the summary and the table, never 1000000."""
    path = tmp_path / "solo.json"
    world_lib.save_world(world(starts=((3.0, 0.0, 3.0),), boxes=False), path)
    out = tmp_path / "study"
    args = ["run", "--world", str(path), "--runs", "2", "--out", str(out), "--set",
            "n_neighbours=0"]  # fmt: skip
    assert cli.main(args + TINY) == 0
    table = capsys.readouterr().out
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert [r["min_interagent"] for r in rows] == ["", ""]
    assert [r["min_obstacle"] for r in rows] == ["", ""]
    assert all(float(r["D"]) >= 0 for r in rows)
    summary = json.loads((out / "summary.json").read_text())["goflock"]
    for name in ("min_interagent", "min_obstacle"):
        assert summary[name] == {"mean": None, "std": None, "ci95": [None, None], "n": 0}
    text = (out / "runs.csv").read_text() + (out / "summary.json").read_text() + table
    assert "1000000" not in text and "1e+06" not in text and "NaN" not in text
    assert table.count("n/a") >= 2
    cols = experiment.read_runs(out / "runs.csv")  # read back (as --resume does)
    assert np.all(np.isnan(cols["min_interagent"]))
