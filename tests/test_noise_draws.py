"""Config.noise_draws (dynamics.resolve_noise): a noise source whose std is a concrete scalar 0
is not drawn at all, and the flights are the same bit for bit as with every draw made; traced
or per-scenario stds keep their draws."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import comm, registry, sim
from goflock_jax import world as world_lib
from goflock_jax.dynamics import make_dynamics
from goflock_jax.params import make_config, make_params, validate_config, with_settings
from goflock_jax.physics import make_physics
from goflock_jax.types import Percept

CFG = make_config(grid_shape=(24, 16, 6), grid_cell=1.0, t_max=2.0, n_neighbours=2,
                  path_steps=24)  # fmt: skip
ALL = with_settings(CFG, noise_draws="pos+vel+gust")
PARAMS = make_params()
ROLLOUT = jax.jit(sim.rollout, static_argnums=1)  # physics traced: cfg's draws as resolved here
FIELDS = ("pos", "vel", "active", "min_interagent", "min_obstacle", "w1")


def small_world():
    return world_lib.make_world(
        boxes=[{"center": [12.0, 0.0, 0.0], "size": [1.0, 4.0, 100.0], "yaw": 0.0}],
        bounds=[[0.0, -8.0, 0.0], [24.0, 8.0, 6.0]],
        starts=[[3.0, -2.0, 3.0], [3.0, 1.0, 3.0], [5.5, 0.0, 3.0]], goal=[21.0, 0.0, 3.0],
        capacity=(2, 1, 1),
    )  # fmt: skip


def fly(cfg, physics, seed=3):
    return ROLLOUT(PARAMS, cfg, small_world(), jax.random.PRNGKey(seed), physics=physics)


def same_bytes(a, b):
    """Equal bit for bit, signs of zeros included."""
    return all(np.asarray(getattr(a, f)).tobytes() == np.asarray(getattr(b, f)).tobytes()
               for f in FIELDS)  # fmt: skip


def test_auto_draws_only_the_sources_with_a_nonzero_concrete_std():
    def drawn(physics, cfg=CFG):
        return comm.resolve(cfg, physics).noise_draws

    assert drawn(make_physics()) == "none"
    assert drawn(make_physics(pos_noise_std=0.5)) == "pos"
    assert drawn(make_physics(vel_noise_std=0.1, gust_std=0.2)) == "vel+gust"
    # one value per scenario (--vary, --randomize): drawn, whatever the values
    assert drawn(make_physics(pos_noise_std=[0.0, 0.0])) == "pos"
    seen = []
    jax.jit(lambda p: seen.append(drawn(p)) or 0)(make_physics())
    assert seen == ["pos+vel+gust"]  # traced (tuning's gradient): every draw
    assert drawn(make_physics(gust_std=0.3), ALL) == "pos+vel+gust"  # explicit: kept
    with pytest.raises(ValueError, match=r"noise_draws = 'pos' draws no gust noise.*gust_std"):
        drawn(make_physics(gust_std=0.3), with_settings(CFG, noise_draws="pos"))
    with pytest.raises(ValueError, match=r"Config.noise_draws = 'wind'; allowed"):
        validate_config(make_config(noise_draws="wind"))


@partial(jax.jit, static_argnums=0)
def ticks(cfg, physics, key):
    """60 navigation ticks of sim's tick path (flock_view, the law, the point mass) toward a
    fixed Percept that only attracts: (pos, vel) f32[60,M,3]."""
    world = small_world()
    far = jnp.full((3, 3), 1e4, jnp.float32)
    percepts = Percept(w1=far, w2=far, w3=far, w4=far, goal_visible=jnp.ones(3, bool))
    dyn = make_dynamics(cfg, world, physics)

    def tick(body, t):
        pos, vel, _, k_vel, _ = sim.flock_view(
            cfg, physics, key, 0, t, body, None, jnp.zeros_like(body.pos)
        )
        cmd = registry.flock_velocities(PARAMS, "goflock", 2, pos, vel, percepts,
                                        world.goal, cfg=cfg, physics=physics)  # fmt: skip
        body = dyn.step(body, cmd, k_vel)
        return body, (body.pos, body.vel)

    body = dyn.init(world.starts.astype(jnp.float32), jax.random.fold_in(key, 1))
    return jax.lax.scan(tick, body, jnp.arange(60))[1]


@pytest.mark.parametrize("fields", [dict(wind_direction=2.5), dict(gust_std=0.3, wind_speed=1.0),
                                    dict(pos_noise_std=0.2)])  # fmt: skip
def test_skipped_draws_give_the_same_ticks_bit_for_bit(fields):
    """Every draw made (std 0 multiplying it) or the zero-std ones skipped: the same bytes. Still
    air "toward" 2.5 rad has a mean wind with a -0.0 component, which the skipped gust's +0.0
    meets instead of a drawn 0 · N(0, 1) of either sign."""
    physics = make_physics(**fields)
    cfg = comm.resolve(CFG, physics)
    assert cfg.noise_draws == {"gust_std": "gust", "pos_noise_std": "pos"}.get(
        next(iter(fields)), "none")  # fmt: skip
    key = jax.random.PRNGKey(5)
    skipped, every = ticks(cfg, physics, key), ticks(ALL, physics, key)
    for a, b in zip(skipped, every, strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


@pytest.mark.slow  # two rollout compiles (~20-60 s on the shared 2-core machine)
def test_a_traced_nonzero_std_still_draws_and_a_zero_one_skips_bit_for_bit():
    quiet = make_physics(wind_speed=1.0)
    noisy = make_physics(pos_noise_std=0.2, vel_noise_std=0.1, gust_std=0.3, wind_speed=1.0)
    traced = fly(CFG, noisy)  # CFG's "auto" resolved inside the trace: every draw
    assert not np.array_equal(np.asarray(traced.pos), np.asarray(fly(CFG, quiet).pos))
    skipped = comm.resolve(CFG, quiet)
    assert skipped.noise_draws == "none"
    assert same_bytes(fly(skipped, quiet), fly(CFG, quiet))
