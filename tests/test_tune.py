"""Tuning: reparametrisation, autodiff vs finite differences, Adam and ES on a tiny case, CLI.

One tiny world (a wall, 3 drones, 1 m cells) and one Config serve every test, so the gradient
and the population objective compile once each (`tune_objective.objective_and_grad` and
`tune_objective.population_objective` are module-level jits keyed on the static arguments).
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import cli, tune, tune_estimators, tune_objective
from goflock_jax import world as world_lib
from goflock_jax.params import (
    load_params,
    make_config,
    make_params,
    validate_params,
    with_settings,
)
from goflock_jax.physics import broadcast_physics, make_physics
from goflock_jax.types import Trajectory

# One perception period (perception_hz = 1 over a 1 s horizon): the Percept is computed once
# from the start positions, so it does not depend on the gains and the stop-gradient policy
# (docs/architecture.md) loses nothing; the rollout is then a smooth function of every gain at
# T > 0.
# |N| = M - 1: the soft neighbour weights are all 1 (tests/test_tune_grad.py has |N| < M - 1).
# max_accel is raised so the point mass's acceleration norm clip (a hard kink with no smooth
# surrogate) never binds: with it binding, φmax's derivative differed from central
# differences by ~30 % (the other six gains agreed within 0.2 %), see docs/tuning.md.
CFG = make_config(
    grid_cell=1.0, grid_shape=(24, 16, 6), path_steps=16, n_neighbours=2, perception_hz=1.0,
    t_max=1.0, collision_response="pass", smooth_temperature=0.25,
)  # fmt: skip
PHYSICS = make_physics(max_accel=1000.0)
OBJ = tune_objective.Objective(obstacle_margin=1.5, agent_margin=1.5)
SPACE = tune_objective.GainSpace(tune_objective.TUNABLE)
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
    maps = tune.precompute_maps(BASE, CFG, worlds, keys)
    return tune_objective.ScenarioSet(worlds, keys, maps, broadcast_physics(PHYSICS, keys.shape[0]))


def value_and_grad(z, batch):
    (value, terms), grad = tune_objective.objective_and_grad(z, BASE, batch, CFG, OBJ, SPACE)
    return float(value), np.asarray(grad), terms


def test_reparametrisation_maps_into_valid_ranges():
    space = tune_objective.GainSpace(tune_objective.TUNABLE)
    rng = np.random.default_rng(0)
    for z in [*rng.normal(0, 5, (20, 7)), np.full(7, 50.0), np.full(7, -50.0)]:
        p = space.to_params(jnp.asarray(z, jnp.float32), make_params())
        validate_params(p)  # raises when out of range (β < τ included)
        assert 0 <= float(p.beta) < float(p.tau)
        assert float(p.delta) == make_params().delta  # never tuned
    z0 = space.from_params(BASE)
    back = space.to_params(z0, make_params())
    for name in tune_objective.TUNABLE:
        assert float(getattr(back, name)) == pytest.approx(float(getattr(BASE, name)), rel=1e-5)
    with pytest.raises(ValueError, match="δ enters perception only"):
        tune_objective.GainSpace(("phi_n", "delta"))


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


@pytest.mark.parametrize("estimator", ["pathwise", "smoothed"])
def test_adam_decreases_the_smooth_objective(scenarios, estimator):
    settings = tune.TuneSettings(
        method="grad", n_scenarios=1, batch=1, steps=4, lr=0.1, temperature=0.25,
        tuned=tune_objective.TUNABLE, objective=OBJ,
        estimator=tune_estimators.Estimator(estimator, sigma=0.05, directions=1),
    )  # fmt: skip
    cfg = with_settings(CFG)
    result = tune.tune(settings, BASE, train=scenarios, progress=False, cfg=cfg)
    assert [r["step"] for r in result.log] == [0, 1, 2, 3]
    per_step = (
        1 if estimator == "pathwise" else 2 * len(tune_objective.TUNABLE) + 1
    )  # forward batches
    assert result.simulations == 4 * per_step
    validate_params(result.params)
    final, _, _ = value_and_grad(SPACE.from_params(result.params), scenarios)
    assert final < result.log[0]["loss"] - 1e-3, (final, result.log[0]["loss"])


@pytest.mark.parametrize("method", ["cmaes", "snes"])
def test_evolution_strategies_run_on_the_exact_form(scenarios, method, tmp_path):
    settings = tune.TuneSettings(
        method=method, n_scenarios=1, batch=1, steps=2, popsize=4, sigma=0.1, objective=OBJ,
        tuned=tune_objective.TUNABLE,
    )  # fmt: skip
    cfg = with_settings(CFG, smooth_temperature=0.0)
    result = tune.tune(settings, BASE, train=scenarios, progress=False, cfg=cfg)
    assert len(result.log) == 2 and result.simulations == 2 * (4 + 1) * 1
    assert all(np.isfinite(r["loss"]) and r["pop_best"] <= r["pop_mean"] for r in result.log)
    validate_params(result.params)
    out = tune.save_result(result, tmp_path / "gains.json")
    loaded = load_params(out)  # readable by goflock run --params
    assert all(np.isclose(float(getattr(loaded, k)), float(getattr(result.params, k)))
               for k in tune_objective.TUNABLE)  # fmt: skip
    data = json.loads(out.read_text())
    assert data["method"] == method and data["simulations"] == result.simulations
    assert set(data["params"]) == set(dataclasses.asdict(BASE))
    log = tune.log_path_for(out).read_text().splitlines()
    assert log[0].startswith("step,loss") and len(log) == 3


def test_smoothed_estimator_is_exact_for_quadratics():
    # antithetic differences cancel the even terms and one orthogonal set spans R^n, so the
    # estimate of a quadratic's gradient is exact (reference: the analytic gradient A z + b)
    rng = np.random.default_rng(3)
    n = 5
    a = rng.normal(size=(n, n))
    a = a @ a.T
    b, z = rng.normal(size=n), rng.normal(size=n)

    def f(x):
        return 0.5 * x @ a @ x + b @ x

    for directions in (1, 3):
        u = np.asarray(
            tune_estimators.smoothing_directions(jax.random.PRNGKey(directions), n, directions)
        )
        assert u.shape == (directions * n, n)
        np.testing.assert_allclose(u[:n] @ u[:n].T, n * np.eye(n), atol=1e-4)  # orthogonal
        sigma = 0.3
        up = np.array([f(z + sigma * v) for v in u])
        down = np.array([f(z - sigma * v) for v in u])
        est = np.asarray(tune_estimators.smoothed_from_losses(u, up, down, sigma))
        np.testing.assert_allclose(est, a @ z + b, rtol=1e-4, atol=1e-4)


def test_robust_pathwise_combinations_match_numpy():
    from scipy import stats

    rng = np.random.default_rng(4)
    grads = rng.standard_cauchy(size=(16, 3)).astype(np.float32)  # heavy tails, as measured
    trimmed = tune_estimators.combine_pathwise(jnp.asarray(grads), "trimmed", trim=0.125)
    np.testing.assert_allclose(trimmed, stats.trim_mean(grads, 0.125, axis=0), rtol=1e-5)
    norms = np.linalg.norm(grads, axis=1)
    capped = grads * np.minimum(1.0, np.median(norms) / norms)[:, None]
    clipped = tune_estimators.combine_pathwise(jnp.asarray(grads), "clipped")
    np.testing.assert_allclose(clipped, capped.mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(
        tune_estimators.combine_pathwise(jnp.asarray(grads), "pathwise"),
        grads.mean(axis=0),
        rtol=1e-5,
    )
    mixed = np.asarray(
        tune_estimators.mix(jnp.asarray([1.0, 1.0, -1.0]), jnp.asarray([0.8, -1.0, -3.0]))
    )
    np.testing.assert_allclose(mixed, [1.0, -1.0, -3.0])  # agrees; wrong sign; off by 3x


@pytest.mark.slow  # its own compiles (the 4-member population, the per-scenario gradients)
def test_hybrid_estimator_takes_switch_gains_by_central_differences(scenarios):
    # the tiny world is smooth, so the pathwise part agrees with central differences within
    # 2 % (the test above); σs and β must be exactly the central differences at fd_step
    est = tune_estimators.Estimator("hybrid", fd_step=0.05)
    z0 = SPACE.from_params(BASE)
    _, grad, used = tune_estimators.estimate_gradient(
        est, z0, BASE, scenarios, CFG, OBJ, SPACE, jax.random.PRNGKey(0)
    )
    assert used == 1 + 2 * 2
    for i, name in enumerate(SPACE.tuned):
        h = est.fd_step if name in ("sigma_s", "beta") else 1e-2
        up = value_and_grad(z0.at[i].add(h), scenarios)[0]
        down = value_and_grad(z0.at[i].add(-h), scenarios)[0]
        fd = (up - down) / (2 * h)
        tol = 1e-3 if name in ("sigma_s", "beta") else 0.02
        assert abs(float(grad[i]) - fd) <= tol * abs(fd), (name, float(grad[i]), fd)


def test_tuner_default_estimator_is_the_best_measured():
    from pathlib import Path

    bench = json.loads((Path(__file__).parents[1] / "docs/tuned/grad.json").read_text())
    assert tune.TuneSettings().estimator.bench_name == bench["best_variant"]


def test_tune_cli_threads_physics_into_every_scenario_set(monkeypatch):
    args = cli.build_parser().parse_args(
        ["tune", "--set", "max_accel=3", "--set", "pos_noise_std=0.1", "--holdout", "0"]
    )
    settings = cli.tune_from_args(args)[0]
    assert dict(settings.physics) == {"max_accel": 3.0, "pos_noise_std": 0.1}
    assert tune.settings_dict(settings)["physics"] == {"max_accel": 3.0, "pos_noise_std": 0.1}

    def worlds(scenario, n, seed, n_agents=None):  # no generator, no planner: the plumbing
        return world_lib.stack_worlds([wall_world()] * n), jax.random.split(
            jax.random.PRNGKey(0), n
        )

    monkeypatch.setattr(tune, "scenario_worlds", worlds)
    monkeypatch.setattr(tune, "precompute_maps", lambda p, c, w, k, chunk=8: jnp.zeros(len(k)))
    lazy = tune.LazyScenarios(BASE, CFG, "pillars", 4, 0, physics=settings.physics_model)
    built = tune.build_scenarios(BASE, CFG, "pillars", 3, 0, physics=settings.physics_model)
    for batch, b in ((lazy.take([0, 2]), 2), (built, 3)):
        np.testing.assert_array_equal(batch.physics.max_accel, np.full(b, 3.0, np.float32))
        np.testing.assert_array_equal(batch.physics.pos_noise_std, np.full(b, 0.1, np.float32))
        np.testing.assert_array_equal(batch.physics.vel_time_constant, np.full(b, 0.3, np.float32))


def test_a_stopped_run_keeps_its_best_validated_logged_gains(tmp_path):
    nan = float("nan")
    rows = [  # validated at steps 0 and 2 (step 2 best), step 3 logged after the last one
        {"step": 0, "loss": 1.0, "phi_n": 6.0, "sigma_s": 1.5, "val_loss": 0.9,
         "val_collision": 0.0, "val_progress": 0.8, "elapsed_s": 10.0, "simulations": 4},
        {"step": 1, "loss": 0.9, "phi_n": 5.0, "sigma_s": 1.4, "val_loss": nan,
         "val_collision": nan, "val_progress": nan, "elapsed_s": 20.0, "simulations": 8},
        {"step": 2, "loss": 0.8, "phi_n": 4.0, "sigma_s": 1.3, "val_loss": 0.7,
         "val_collision": 0.0, "val_progress": 0.6, "elapsed_s": 30.0, "simulations": 12},
        {"step": 3, "loss": 0.7, "phi_n": 3.0, "sigma_s": 1.2, "val_loss": nan,
         "val_collision": nan, "val_progress": nan, "elapsed_s": 40.0, "simulations": 16},
    ]  # fmt: skip
    tune.write_log(rows, tmp_path / "run.log.csv")
    settings = tune.TuneSettings(n_scenarios=4, batch=1, steps=10, n_val=2)
    result = tune.result_from_log(tmp_path / "run.log.csv", settings)
    assert result.best_step == 2 and result.simulations == 16
    assert float(result.params.phi_n) == 4.0 and float(result.params.sigma_s) == pytest.approx(1.3)
    assert float(result.params.phi_g) == 6.0  # not logged: the initial gains
    assert [c["step"] for c in result.validation["curve"]] == [0, 2]
    assert result.validation["stopped_after_step"] == 3


def test_collision_penalty_is_charged_once_per_scenario():
    world = wall_world()
    t, m = 4, 3
    pos = np.asarray(world.starts, np.float32)[None].repeat(t, 0)
    traj = Trajectory(
        pos=jnp.asarray(pos), vel=jnp.zeros((t, m, 3)), active=jnp.ones(t, bool),
        min_interagent=jnp.asarray([2.0, 0.2, 0.1, 2.0]), min_obstacle=jnp.full(t, 3.0),
        w1=jnp.zeros((t, m, 3)), planner_converged=jnp.asarray(True),
    )  # fmt: skip
    clear = dataclasses.replace(traj, min_interagent=jnp.full(t, 2.0))
    hit, safe = (
        tune_objective.trajectory_loss(OBJ, world, traj),
        tune_objective.trajectory_loss(OBJ, world, clear),
    )
    assert float(hit.collision) == 1.0 and float(safe.collision) == 0.0
    assert float(hit.total - safe.total) == pytest.approx(OBJ.w_collision)
    obstacle = dataclasses.replace(clear, min_obstacle=jnp.asarray([3.0, 0.29, 3.0, 3.0]))
    assert float(tune_objective.trajectory_loss(OBJ, world, obstacle).collision) == 1.0


def test_truncated_rollout_equals_the_full_one_forward_and_when_untruncated(scenarios):
    z0 = SPACE.from_params(BASE)
    full_terms, full = tune_estimators.per_scenario_grads(z0, BASE, scenarios, CFG, OBJ, SPACE)
    # CFG has one perception period: truncating to >= 1 s keeps every period's gradient
    trunc_terms, trunc = tune_estimators.per_scenario_grads(
        z0, BASE, scenarios, CFG, OBJ, SPACE, 1.0
    )
    np.testing.assert_array_equal(full_terms.total, trunc_terms.total)
    np.testing.assert_allclose(trunc, full, rtol=1e-5, atol=1e-7)
    _, grad, _ = value_and_grad(z0, scenarios)  # checked against central differences above
    np.testing.assert_allclose(full[0], grad, rtol=1e-4, atol=1e-6)


def test_tuning_keeps_the_best_validated_gains(scenarios):
    settings = tune.TuneSettings(
        method="cmaes", n_scenarios=1, batch=1, steps=3, popsize=4, sigma=0.5, objective=OBJ,
        tuned=tune_objective.TUNABLE, val_every=1,
    )  # fmt: skip
    cfg = with_settings(CFG, smooth_temperature=0.0)
    result = tune.tune(settings, BASE, train=scenarios, val=scenarios, progress=False, cfg=cfg)
    curve = result.validation["curve"]
    assert [c["step"] for c in curve] == [0, 1, 2, 3]  # every generation's mean and the final
    best = min(range(len(curve)), key=lambda k: curve[k]["total"])
    assert result.best_step == curve[best]["step"]
    # the returned gains reproduce the best validated figure (reference: a fresh evaluation)
    terms = tune_objective.batch_objective(
        result.params,
        cfg,
        OBJ,
        scenarios.worlds,
        scenarios.keys,
        scenarios.maps,
        "while",
        scenarios.physics,
    )
    assert float(terms.total) == pytest.approx(curve[best]["total"], rel=1e-6)
    running = [r["best_val"] for r in result.log]
    assert running == sorted(running, reverse=True)  # best so far never rises
    assert all(r["pop_best"] <= r["pop_mean"] for r in result.log)


def test_population_objective_is_one_batched_call(scenarios):
    zs = jnp.stack([SPACE.from_params(BASE)] * 5)
    cfg = with_settings(CFG, smooth_temperature=0.0)
    terms = tune_objective.population_objective(zs, BASE, scenarios, cfg, OBJ, SPACE)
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
    (["--estimator", "magic"], "--estimator 'magic'"),
    (["--smooth-sigma", "0"], "--smooth-sigma 0.0"),
    (["--directions", "0"], "--directions 0"),
    (["--validation", "-1"], "--validation -1"),
    (["--validation-seed", "0"], "--validation-seed 0 must differ from --seed"),
    (["--holdout-seed", "1000"], "must differ from the validation seed"),
    (["--set", "max_accel=-1"], "Physics.max_accel"),
    (["--set", "max_accel=fast"], "Physics.max_accel must be a number"),
    (["--set", "collision_response=contact", "--set", "drone_radius=0.5"], "drone_radius"),
    (["--fd-step", "0"], "--fd-step 0.0"),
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


def test_flight_comparison_uses_wilson_intervals_and_counts(tmp_path):
    from scipy import stats

    def summary(name, n, succ, coll, av):
        row = {"n_runs": n, "success_rate": succ / n, "collision_rate": coll / n}
        for key in ("CS", "D", "time_to_goal", "min_obstacle", "min_interagent"):
            row[key] = {"mean": 1.0, "ci95": [0.9, 1.1]}
        row["AV"] = {"mean": av, "ci95": [av - 0.01, av + 0.01]}
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({"goflock": row}))
        return path

    files = {
        "paper": summary("paper", 256, 255, 1, 1.50),
        "fast": summary("fast", 256, 250, 2, 1.7),
        "good": summary("good", 256, 256, 0, 1.6),
    }
    out = tune.compare_flights(files, "paper")
    ref = stats.binomtest(250, 256).proportion_ci(method="wilson")
    assert out["fast"]["success_ci95"] == pytest.approx((ref.low, ref.high), rel=1e-6)
    assert out["fast"]["beats_baseline"] == {
        "AV_higher": True, "success_not_lower": False, "collisions_not_higher": False,
        "all": False,
    }  # fmt: skip
    assert out["good"]["beats_baseline"]["all"]


def _bench_grad():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "bench/grad.py"
    spec = importlib.util.spec_from_file_location("bench_grad", path)
    grad = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(grad)
    return grad


def test_bench_grad_chunks_must_divide_the_scenarios(capsys):
    grad = _bench_grad()
    with pytest.raises(SystemExit):
        grad.main(["--scenarios", "10", "--chunk", "4", "--json", "unused.json"])
    assert "--chunk 4 must divide --scenarios 10" in capsys.readouterr().err
    # the chunks' means combine to the batch mean (equal chunks), in float64
    chunks = [np.float32([1.0, 2.0]), np.float32([4.0, 8.0])]
    np.testing.assert_array_equal(grad.chunk_mean(chunks), [2.5, 5.0])


def test_bench_agreement_tests_unresolved_gains_within_their_standard_error():
    grad = _bench_grad()

    def entry(estimate, fd):
        rel = abs(estimate - fd) / abs(fd)
        return {"estimate": estimate, "fd_h0.1": fd, "sign_ok_h0.1": estimate * fd > 0,
                "rel_err_h0.1": rel}  # fmt: skip

    se = {"se_h0.1": 1.0}
    # |FD| = 3 SE: resolved, so the sign and the 25 % test decide
    assert grad.agreement(entry(3.5, 3.0), se, 0.1, 0.25) == (True, True)
    assert grad.agreement(entry(4.0, 3.0), se, 0.1, 0.25) == (True, False)  # 33 % off
    # |FD| = 1 SE: unresolved, any estimate within 2 SE of it agrees, whatever its sign
    assert grad.agreement(entry(-0.9, 1.0), se, 0.1, 0.25) == (False, True)
    assert grad.agreement(entry(-1.1, 1.0), se, 0.1, 0.25) == (False, False)
    # without a standard error every difference counts as resolved
    assert grad.agreement(entry(-0.9, 1.0), None, 0.1, 0.25) == (True, False)
