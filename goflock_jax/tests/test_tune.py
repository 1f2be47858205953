"""Tuning: reparametrisation, autodiff vs finite differences, Adam and ES on a tiny case, CLI.

One tiny world (a wall, 3 drones, 1 m cells) and one Config serve every test, so the gradient
and the population objective compile once each (`tune.objective_and_grad` and
`tune.population_objective` are module-level jits keyed on the static arguments).
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import cli, tune
from goflock_jax import world as world_lib
from goflock_jax.params import Config, load_params, make_params, validate_params

# One perception period (perception_hz = 1 over a 1 s horizon): the Percept is computed once
# from the start positions, so it does not depend on the gains and the stop-gradient policy
# (DESIGN.md) loses nothing; the rollout is then a smooth function of every gain at T > 0.
# |N| = M - 1: the soft neighbour weights are all 1 (their threshold d_mid is stop-gradient).
# max_accel is raised so the point mass's acceleration norm clip (a hard kink with no smooth
# surrogate) never binds: with it binding, φmax's derivative differed from central
# differences by ~30 % (the other six gains agreed within 0.2 %), see docs/tuning.md.
CFG = Config(
    grid_cell=1.0, grid_shape=(24, 16, 6), path_steps=16, n_neighbours=2, perception_hz=1.0,
    t_max=1.0, collision_response="pass", smooth_temperature=0.25, max_accel=1000.0,
)  # fmt: skip
OBJ = tune.Objective(obstacle_margin=1.5, agent_margin=1.5)
SPACE = tune.GainSpace(tune.TUNABLE)
BASE = make_params(phi_max=3.0)


def wall_world():
    return world_lib.make_world(
        boxes=[{"center": [7.0, 0.0, 0.0], "size": [1.0, 6.0, 100.0], "yaw": 0.3}],
        bounds=[[0.0, -8.0, 0.0], [24.0, 8.0, 6.0]],
        starts=[[5.3, -1.5, 3.0], [5.0, 1.2, 3.0], [3.0, 0.0, 3.2]],
        goal=[21.0, 0.5, 3.0], capacity=(1, 1, 1),
    )  # fmt: skip


@pytest.fixture(scope="module")
def scenarios():
    worlds = world_lib.stack_worlds([wall_world()])
    keys = jax.random.PRNGKey(0)[None]
    return tune.ScenarioSet(worlds, keys, tune.precompute_maps(BASE, CFG, worlds, keys))


def value_and_grad(z, batch):
    (value, terms), grad = tune.objective_and_grad(z, BASE, batch, CFG, OBJ, SPACE)
    return float(value), np.asarray(grad), terms


def test_reparametrisation_maps_into_valid_ranges():
    space = tune.GainSpace(tune.TUNABLE)
    rng = np.random.default_rng(0)
    for z in [*rng.normal(0, 5, (20, 7)), np.full(7, 50.0), np.full(7, -50.0)]:
        p = space.to_params(jnp.asarray(z, jnp.float32), make_params())
        validate_params(p)  # raises when out of range (β < τ included)
        assert 0 <= float(p.beta) < float(p.tau)
        assert float(p.delta) == make_params().delta  # never tuned
    z0 = space.from_params(BASE)
    back = space.to_params(z0, make_params())
    for name in tune.TUNABLE:
        assert float(getattr(back, name)) == pytest.approx(float(getattr(BASE, name)), rel=1e-5)
    with pytest.raises(ValueError, match="δ enters perception only"):
        tune.GainSpace(("phi_n", "delta"))


def test_gradient_matches_central_differences_for_every_gain(scenarios):
    z0 = SPACE.from_params(BASE)
    value, grad, terms = value_and_grad(z0, scenarios)
    assert np.isfinite(value) and np.all(np.isfinite(grad))
    assert float(terms.obstacle) > 0 and float(terms.spacing) > 0  # every term is active
    h = 1e-2  # in z = log(gain): a 1 % change; float32 round-off ~1e-7 / h ≪ the gradients
    for i, name in enumerate(SPACE.tuned):
        up = value_and_grad(z0.at[i].add(h), scenarios)[0]
        down = value_and_grad(z0.at[i].add(-h), scenarios)[0]
        fd = (up - down) / (2 * h)
        assert abs(fd) > 1e-3, (name, fd)
        assert abs(grad[i] - fd) <= 0.02 * abs(fd), (name, grad[i], fd)


def test_adam_decreases_the_smooth_objective(scenarios):
    settings = tune.TuneSettings(
        method="grad", n_scenarios=1, batch=1, steps=4, lr=0.1, temperature=0.25,
        tuned=tune.TUNABLE, objective=OBJ,
    )  # fmt: skip
    cfg = dataclasses.replace(CFG)
    result = tune.tune(settings, BASE, train=scenarios, progress=False, cfg=cfg)
    assert [r["step"] for r in result.log] == [0, 1, 2, 3]
    assert result.simulations == 4
    validate_params(result.params)
    final, _, _ = value_and_grad(SPACE.from_params(result.params), scenarios)
    assert final < result.log[0]["loss"] - 1e-3, (final, result.log[0]["loss"])


@pytest.mark.parametrize("method", ["cmaes", "snes"])
def test_evolution_strategies_run_on_the_exact_form(scenarios, method, tmp_path):
    settings = tune.TuneSettings(
        method=method, n_scenarios=1, batch=1, steps=2, popsize=4, sigma=0.1, objective=OBJ,
        tuned=tune.TUNABLE,
    )  # fmt: skip
    cfg = dataclasses.replace(CFG, smooth_temperature=0.0)
    result = tune.tune(settings, BASE, train=scenarios, progress=False, cfg=cfg)
    assert len(result.log) == 2 and result.simulations == 2 * (4 + 1) * 1
    assert all(np.isfinite(r["loss"]) and r["pop_best"] <= r["pop_mean"] for r in result.log)
    validate_params(result.params)
    out = tune.save_result(result, tmp_path / "gains.json")
    loaded = load_params(out)  # readable by goflock run --params
    assert all(np.isclose(float(getattr(loaded, k)), float(getattr(result.params, k)))
               for k in tune.TUNABLE)  # fmt: skip
    data = json.loads(out.read_text())
    assert data["method"] == method and data["simulations"] == result.simulations
    assert set(data["params"]) == set(dataclasses.asdict(BASE))
    log = tune.log_path_for(out).read_text().splitlines()
    assert log[0].startswith("step,loss") and len(log) == 3


def test_population_objective_is_one_batched_call(scenarios):
    zs = jnp.stack([SPACE.from_params(BASE)] * 5)
    cfg = dataclasses.replace(CFG, smooth_temperature=0.0)
    terms = tune.population_objective(zs, BASE, scenarios, cfg, OBJ, SPACE)
    assert terms.total.shape == (5,)
    assert np.allclose(terms.total, terms.total[0])


def test_tuned_gains_file_is_read_by_goflock_run(tmp_path):
    gains = {"params": {"phi_n": 4.0, "sigma_s": 1.2}, "method": "grad", "wall_time_s": 1.0}
    path = tmp_path / "g.json"
    path.write_text(json.dumps(gains))
    args = cli.build_parser().parse_args(["run", "--params", str(path), "--runs", "1"])
    study = cli.study_from_args(args)
    assert float(study.params.phi_n) == 4.0
    assert float(study.params.sigma_s) == pytest.approx(1.2)


BAD = [
    (["--method", "nope"], "--method 'nope'"),
    (["--scenario", "moon"], "--scenario 'moon'"),
    (["--scenarios", "0"], "--scenarios 0 must be an integer in [1, inf)"),
    (["--scenarios", "4", "--batch", "8"], "--batch 8 must be at most --scenarios 4"),
    (["--steps", "0"], "--steps/--generations 0"),
    (["--temperature", "0"], "--temperature 0.0 must be > 0 for --method grad"),
    (["--tune", "phi_n,delta"], "δ enters perception only"),
    (["--tune", "phi_q"], "--tune 'phi_q': unknown gain"),
    (["--method", "openes", "--popsize", "5"], "must be even for openes"),
    (["--method", "cmaes", "--popsize", "1"], "--popsize 1 must be an integer in [2, inf)"),
    (["--out", "gains.txt"], "must end in .json"),
    (["--set", "phi_o=-1"], "Params.phi_o"),
    (["--set", "t_max=5"], "--set t_max: set by tune itself"),
    (["--set", "collision_response=stop"], "'stop' cannot be tuned"),
    (["--agents", "3"], "n_neighbours = 3 must be in [0, 2]"),
    (["--horizon", "-1"], "--horizon -1.0"),
    (["--holdout-seed", "0"], "must differ from --seed"),
]


@pytest.mark.parametrize("extra,message", BAD)
def test_tune_cli_refuses_bad_options_before_compiling(extra, message, monkeypatch, capsys):
    def boom(*a, **k):
        raise AssertionError("reached the tuning (compilation) with bad options")

    monkeypatch.setattr(tune, "tune", boom)
    monkeypatch.setattr(tune, "build_scenarios", boom)
    assert cli.main(["tune", "--quiet", *extra]) == 2
    err = capsys.readouterr().err
    assert "goflock: error:" in err and message in err, err
