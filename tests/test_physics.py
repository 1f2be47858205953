"""The traced physical model: validation, batches of different Physics equal their scenarios
alone bit for bit, the defaults equal physics=None, and another value never recompiles."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import cli, sim
from goflock_jax import world as world_lib
from goflock_jax.params import Config, make_config, make_params, validate_config, with_settings
from goflock_jax.physics import PHYSICS_DEFAULTS, PHYSICS_RANGES, Physics, make_physics
from goflock_jax.types import replace

BOUNDS = [[0.0, -8.0, 0.0], [24.0, 8.0, 6.0]]
CFG = make_config(grid_shape=(24, 16, 6), grid_cell=1.0, t_max=3.0, n_neighbours=2, path_steps=24)
SINGLE = jax.jit(sim.rollout, static_argnums=1)


def small_world(dy=0.0):
    return world_lib.make_world(
        boxes=[{"center": [12.0, dy, 0.0], "size": [1.0, 4.0, 100.0], "yaw": 0.1}],
        bounds=BOUNDS, starts=[[3.0, -2.0 + dy, 3.0], [3.0, 1.0, 3.0], [5.5, 0.0, 3.0]],
        goal=[21.0, 0.0, 3.0], capacity=(2, 1, 1),
    )  # fmt: skip


def test_defaults_and_float32_leaves():
    p = make_physics()
    for name, value in PHYSICS_DEFAULTS.items():
        leaf = getattr(p, name)
        assert leaf.dtype == jnp.float32 and leaf.shape == ()
        assert float(leaf) == np.float32(value)
    assert make_physics(max_accel=[4.0, 5.0]).max_accel.shape == (2,)


@pytest.mark.parametrize("name", sorted(PHYSICS_RANGES))
def test_out_of_range_values_name_the_field_and_range(name):
    lo, hi, lo_in, hi_in = PHYSICS_RANGES[name]
    bad = [lo - 1.0 if lo_in else lo, math.nan, math.inf]
    if not math.isinf(hi):
        bad.append(hi + 0.5)
    for value in bad:
        with pytest.raises(ValueError, match=rf"Physics\.{name} .*allowed range"):
            make_physics(**{name: value})
    # a batched leaf is checked element by element
    with pytest.raises(ValueError, match=rf"Physics\.{name}"):
        make_physics(**{name: [PHYSICS_DEFAULTS[name], bad[0]]})


def test_unknown_and_non_numeric_fields_are_errors():
    with pytest.raises(ValueError, match="unknown Physics field"):
        make_physics(drone_mass=1.0)
    with pytest.raises(ValueError, match="Physics.max_accel must be a number"):
        make_physics(max_accel="fast")


def test_physics_field_given_to_config_says_where_it_lives():
    for name in PHYSICS_DEFAULTS:
        with pytest.raises(ValueError, match=rf"{name} is a field of .*Physics"):
            Config(**{name: 1.0})
        with pytest.raises(ValueError, match="Physics"):
            make_config(**{name: 1.0})


def test_drone_radius_below_collision_radius_under_contact():
    cfg = with_settings(CFG, collision_response="contact")
    validate_config(cfg)
    w = small_world()
    with pytest.raises(ValueError, match=r"drone_radius = 0.3 must be below Config.collision_r"):
        sim.rollout(make_params(), cfg, w, jax.random.PRNGKey(0), physics=make_physics(
            drone_radius=0.3))  # fmt: skip
    with pytest.raises(ValueError, match=r"Physics.drone_radius"):  # one scenario of a batch
        sim.batch_rollout(
            make_params(), cfg, world_lib.stack_worlds([w, w]), jax.random.split(
                jax.random.PRNGKey(0), 2), physics=make_physics(drone_radius=[0.1, 0.35]),
        )  # fmt: skip


def test_batched_leaf_of_the_wrong_size_is_an_error():
    worlds = world_lib.stack_worlds([small_world(0.3), small_world(-0.5)])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    with pytest.raises(ValueError, match=r"Physics.max_accel has shape \(3,\)"):
        sim.batch_rollout(make_params(), CFG, worlds, keys, physics=make_physics(
            max_accel=[5.0, 6.0, 7.0]))  # fmt: skip


VARIED = dict(  # one value per scenario; scenario 0 noiseless, scenario 1 noisy
    pos_noise_std=[0.0, 0.4], vel_noise_std=[0.15, 0.0], vel_time_constant=[0.3, 0.5],
    max_accel=[6.0, 3.5], wind_speed=[2.0, 0.0], wind_direction=[0.5, 0.0], gust_std=[0.0, 0.6],
    gust_time_constant=[2.0, 1.0], wind_drag=[0.3, 0.5], vel_time_constant_spread=[0.2, 0.0],
    max_accel_spread=[0.0, 0.3],
)  # fmt: skip


def test_batch_of_different_physics_equals_each_scenario_alone_bitwise():
    worlds = world_lib.stack_worlds([small_world(0.3), small_world(-0.5)])
    keys = jnp.stack([jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
    for loop in ("vmap", "map"):
        cfg = with_settings(CFG, scenario_loop=loop)
        varied = make_physics(**VARIED)
        batched = sim.batch_rollout(make_params(), cfg, worlds, keys, physics=varied)
        for i in range(2):
            scalar = make_physics(**{k: v[i] for k, v in VARIED.items()})
            alone = SINGLE(make_params(), CFG, world_lib.world_at(worlds, i), keys[i],
                           physics=scalar)  # fmt: skip
            for name in ("pos", "vel", "active", "min_interagent", "min_obstacle", "w1"):
                np.testing.assert_array_equal(
                    np.asarray(getattr(batched, name)[i]), np.asarray(getattr(alone, name))
                )
    # the values matter: scenario 1 alone under scenario 0's physics flies otherwise
    other = SINGLE(make_params(), CFG, world_lib.world_at(worlds, 1), keys[1],
                   physics=make_physics(**{k: v[0] for k, v in VARIED.items()}))  # fmt: skip
    assert not np.array_equal(np.asarray(other.pos), np.asarray(batched.pos[1]))


def test_explicit_default_physics_equals_none_bitwise():
    w, key = small_world(0.3), jax.random.PRNGKey(4)
    for run in (sim.rollout, jax.jit(sim.rollout, static_argnums=1)):
        a = run(make_params(), CFG, w, key)
        b = run(make_params(), CFG, w, key, physics=make_physics())
        np.testing.assert_array_equal(np.asarray(a.pos), np.asarray(b.pos))
        np.testing.assert_array_equal(np.asarray(a.vel), np.asarray(b.vel))


def test_zero_noise_equals_the_noise_free_flight_bitwise():
    """pos_noise_std = 0 is exactly no noise (the key is still split, the draw discarded)."""
    w, key = small_world(-0.5), jax.random.PRNGKey(5)
    quiet = SINGLE(make_params(), CFG, w, key, physics=make_physics(pos_noise_std=0.0))
    noisy = SINGLE(make_params(), CFG, w, key, physics=make_physics(pos_noise_std=0.5))
    assert not np.array_equal(np.asarray(quiet.pos), np.asarray(noisy.pos))
    other_key = SINGLE(make_params(), CFG, w, jax.random.PRNGKey(6))
    np.testing.assert_array_equal(np.asarray(quiet.pos), np.asarray(other_key.pos))


def _pose_errors(physics, n_drones, n_ticks, key):
    """Each tick's pose error as sim's ticks step it (f32[n_ticks, n_drones, 3]), from the
    stationary initial error, at positions 0."""
    pos = jnp.zeros((n_drones, 3))
    k_init, k_ticks = jax.random.split(key)
    e0 = physics.pos_noise_std * jax.random.normal(k_init, pos.shape)

    def tick(e, k):
        believed, e = sim._believed(physics, CFG, pos, e, k)
        return e, believed

    return jax.lax.scan(tick, e0, jax.random.split(k_ticks, n_ticks))[1]


def test_correlated_pose_error_has_the_gauss_markov_statistics():
    """pos_noise_tau > 0: the error has the stationary std σ and the autocorrelation
    exp(-k·dt/τ) of a first-order Gauss-Markov process (analytic), and a tick that does not
    advance repeats the error; τ = 0 is a fresh draw each tick (no correlation)."""
    sigma, tau, dt = 0.5, 0.4, 1.0 / CFG.nav_hz
    errs = np.asarray(_pose_errors(make_physics(pos_noise_std=sigma, pos_noise_tau=tau),
                                   2000, 120, jax.random.PRNGKey(0)))  # fmt: skip
    assert errs.std() == pytest.approx(sigma, rel=0.01)
    for lag in (1, 6, 24):
        r = np.mean(errs[lag:] * errs[:-lag]) / np.mean(errs * errs)
        assert r == pytest.approx(math.exp(-lag * dt / tau), abs=0.01), lag
    white = np.asarray(_pose_errors(make_physics(pos_noise_std=sigma), 2000, 30,
                                    jax.random.PRNGKey(1)))  # fmt: skip
    assert white.std() == pytest.approx(sigma, rel=0.02)
    assert abs(np.mean(white[1:] * white[:-1]) / np.mean(white * white)) < 0.02
    physics = make_physics(pos_noise_std=sigma, pos_noise_tau=tau)
    pos, e = jnp.ones((4, 3)), jnp.full((4, 3), 0.3)
    again, kept = sim._believed(physics, CFG, pos, e, jax.random.PRNGKey(2), advance=False)
    np.testing.assert_array_equal(np.asarray(kept), np.asarray(e))
    np.testing.assert_array_equal(np.asarray(again), np.asarray(pos + e))


def test_correlated_pose_noise_flies_and_without_noise_is_the_quiet_flight():
    """A flight with a correlated pose error is finite and differs from the white one of the
    same σ; with σ = 0 any τ is exactly the noise-free flight; d(loss)/dτ is finite at τ = 0."""
    w, key = small_world(-0.5), jax.random.PRNGKey(5)
    quiet = SINGLE(make_params(), CFG, w, key, physics=make_physics())
    still = SINGLE(make_params(), CFG, w, key, physics=make_physics(pos_noise_tau=1.0))
    np.testing.assert_array_equal(np.asarray(quiet.pos), np.asarray(still.pos))
    white = SINGLE(make_params(), CFG, w, key, physics=make_physics(pos_noise_std=0.5))
    slow = SINGLE(
        make_params(), CFG, w, key, physics=make_physics(pos_noise_std=0.5, pos_noise_tau=1.0)
    )
    assert np.isfinite(np.asarray(slow.pos)).all()
    assert not np.array_equal(np.asarray(white.pos), np.asarray(slow.pos))
    base = make_physics(pos_noise_std=0.5)
    grad = jax.grad(
        lambda tau: jnp.sum(
            sim._believed(replace(base, pos_noise_tau=tau), CFG, jnp.zeros((3, 3)),
                          jnp.ones((3, 3)), jax.random.PRNGKey(0))[0]
        )
    )  # fmt: skip
    assert np.isfinite(float(grad(0.0))) and np.isfinite(float(grad(0.5)))


class CompileCounter:
    """Counts XLA backend compilations (jax.monitoring's compile-duration event)."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.count = 0
        jax.monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, **kwargs):
        if event == self.EVENT:
            self.count += 1

    def close(self):
        jax.monitoring.unregister_event_duration_listener(self._listen)


def test_another_physics_value_does_not_recompile_a_batch_but_a_config_change_does():
    worlds = world_lib.stack_worlds([small_world(0.3), small_world(-0.5)])
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    run = sim.batch_rollout
    # every noise source on (a std that is a concrete 0 skips its draws: another program)
    noise = dict(pos_noise_std=0.1, vel_noise_std=0.1, gust_std=0.1)
    run(make_params(), CFG, worlds, keys, physics=make_physics(**noise))
    size = run._cache_size()
    counter = CompileCounter()
    try:
        run(make_params(), CFG, worlds, keys, physics=make_physics(**{**noise,
            "pos_noise_std": 0.5}))  # fmt: skip
        run(make_params(), CFG, worlds, keys, physics=make_physics(**noise, vel_time_constant=0.5))
        run(make_params(), CFG, worlds, keys, physics=make_physics(**noise,
            max_yaw_rate=2.0, drone_radius=0.2, heading_gain=0.7, siphon_gain=2.0))  # fmt: skip
        run(make_params(), CFG, worlds, keys, physics=make_physics(**{**noise,
            "wind_speed": 3.0, "gust_std": 0.5, "max_accel_spread": 0.2}))  # fmt: skip
        assert run._cache_size() == size and counter.count == 0
        run(make_params(), with_settings(CFG, t_max=2.0), worlds, keys)  # Config: compiles
        assert run._cache_size() == size + 1 and counter.count >= 1
    finally:
        counter.close()


def test_study_with_another_set_physics_value_does_not_recompile(tmp_path):
    """`goflock run --set pos_noise_std=...` twice: the second study compiles nothing."""
    world = tmp_path / "w.json"
    world_lib.save_world(small_world(0.3), world)
    # pose noise on in every study (a std that is a concrete 0 skips its draws: another program)
    args = ["run", "--world", str(world), "--runs", "2", "--chunk", "2", "--quiet",
            "--devices", "1", "--set", "t_max=2", "--set", "n_neighbours=2",
            "--set", "grid_cell=1.0", "--set", "path_steps=24",
            "--set", "pos_noise_std=0.2"]  # fmt: skip
    assert cli.main(args + ["--out", str(tmp_path / "a")]) == 0
    counter = CompileCounter()
    try:
        for i, setting in enumerate(["pos_noise_std=0.5", "vel_time_constant=0.5"]):
            out = str(tmp_path / f"b{i}")
            assert cli.main(args + ["--out", out, "--set", setting]) == 0
        assert counter.count == 0
        assert cli.main(args + ["--out", str(tmp_path / "c"), "--set", "t_max=1.5"]) == 0
        assert counter.count >= 1  # a Config field compiles again
    finally:
        counter.close()
    runs = [(tmp_path / d / "runs.csv").read_text() for d in ("a", "b0", "b1")]
    assert runs[0] != runs[1] and runs[0] != runs[2]  # the values were used


def test_study_records_physics(tmp_path):
    import json

    world = tmp_path / "w.json"
    world_lib.save_world(small_world(0.3), world)
    out = tmp_path / "s"
    toml = tmp_path / "study.toml"
    toml.write_text("[physics]\nmax_accel = 4.5\n\n[config]\nt_max = 1.0\n")
    assert cli.main(["run", "--world", str(world), "--runs", "1", "--quiet", "--devices", "1",
                     "--config", str(toml), "--set", "n_neighbours=2", "--set", "grid_cell=1.0",
                     "--set", "vel_noise_std=0.25", "--out", str(out)]) == 0  # fmt: skip
    study = json.loads((out / "study.json").read_text())
    assert study["physics"]["max_accel"] == 4.5 and study["physics"]["vel_noise_std"] == 0.25
    assert study["config"]["t_max"] == 1.0
    assert "max_accel" not in json.dumps(study["config"])
    assert isinstance(Physics(**study["physics"]), Physics)
    from goflock_jax import replay

    assert float(replay.load_study(out).physics.max_accel) == 4.5
    # a study.json of the time the physical model was part of Config
    study["config"].update(study.pop("physics"))
    (out / "study.json").write_text(json.dumps(study))
    again = replay.load_study(out)
    assert float(again.physics.max_accel) == 4.5 and float(
        again.physics.drone_radius
    ) == np.float32(0.15)
    with pytest.raises(ValueError, match="unknown field 'drone_mass'"):
        cli.study_from_args(cli.build_parser().parse_args(["run", "--set", "drone_mass=1"]))
