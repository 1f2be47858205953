"""Depth perception backend: finite Percepts, w2 against the exact geometry, a wall blocks the
goal, drone masking, exact warm start, conservative inflation, batch = one at a time, rollout."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import depth_perception, geometry, sim
from goflock_jax import world as world_lib
from goflock_jax.params import validate_config, with_settings
from goflock_jax.physics import make_physics

from helpers import DEPTH_CFG as CFG
from helpers import DEPTH_PARAMS as PARAMS
from helpers import DEPTH_STARTS as STARTS
from helpers import depth_world as make
from helpers import far_box, wall_box

RADIUS_03 = make_physics(drone_radius=0.3)


@jax.jit
def _update(world, pos, key):
    state = depth_perception.init(PARAMS, CFG, world, key)
    return depth_perception.update(PARAMS, CFG, world, state, pos, jnp.zeros_like(pos), key)


def update_once(world):
    return _update(world, world.starts, jax.random.PRNGKey(0))


def test_percepts_finite_and_converged():
    world = make([wall_box(), far_box()], STARTS, [6.0, 0.0, 2.0])
    state, pc, converged = update_once(world)
    for leaf in jax.tree_util.tree_leaves(pc):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert bool(converged)
    assert state.log_odds.shape == (2, *CFG.depth.map_shape)
    assert np.any(np.asarray(state.log_odds[0]) > 0)  # the wall was mapped


@pytest.mark.parametrize("dy", [0.0, 0.7])
def test_w2_close_to_exact_nearest_point(dy):
    # a tall pillar 2.5 m ahead, in view
    box = {"center": [2.5, dy, 0.0], "size": [0.6, 0.6, 100.0], "yaw": 0.3}
    world = make([box, far_box()], STARTS, [10.0, 0.0, 2.0])
    _, pc, _ = update_once(world)
    p = np.asarray(world.starts[0])
    exact, d_exact = geometry.nearest_obstacle_point(world, world.starts[0])
    w2 = np.asarray(pc.w2[0])
    # w2 is the nearest point of the occupied cubes: never farther than the surface, at most a
    # cell diagonal nearer, and within about a cell of the exact nearest point
    d_map = np.linalg.norm(w2 - p)
    assert d_map <= float(d_exact) + 1e-4
    assert d_map >= float(d_exact) - CFG.planner.grid_cell * 3**0.5
    assert np.linalg.norm(w2 - np.asarray(exact)) < 1.5 * CFG.planner.grid_cell


def test_wall_blocks_goal_and_w1_goes_beside_it():
    goal = [5.5, 0.0, 2.0]  # inside the window and camera range, behind the wall
    open_world = make([far_box(), far_box()], STARTS, goal)
    _, pc_open, _ = update_once(open_world)
    assert bool(pc_open.goal_visible[0])
    np.testing.assert_allclose(np.asarray(pc_open.w1[0]), goal)

    world = make([wall_box(half_width=2.0), far_box()], STARTS, goal)
    _, pc, _ = update_once(world)
    assert not bool(pc.goal_visible[0])
    w1 = np.asarray(pc.w1[0])
    assert abs(w1[1]) > 2.0  # beside the wall (its half width is 2 m) ...
    assert w1[0] < 3.5  # ... not behind it
    # the obstacle points lie on the wall's near face
    assert abs(float(pc.w2[0][0]) - 2.25) < CFG.planner.grid_cell


def test_masked_mode_removes_the_neighbour():
    starts = [[0.0, 0.0, 2.0], [2.0, 0.0, 2.0]]  # drone 1 right in front of drone 0
    world = make([far_box(), far_box()], starts, [10.0, 0.0, 2.0])
    pos = world.starts
    images = {}
    for mode in ("invisible", "visible", "masked"):
        cfg = with_settings(CFG, drone_visibility=mode)
        state = depth_perception.init(PARAMS, cfg, world, jax.random.PRNGKey(0))
        images[mode] = np.asarray(
            depth_perception.depth_images(cfg, world, state, pos, physics=RADIUS_03)[0]
        )
    assert np.all(np.isinf(images["invisible"]))
    seen = np.isfinite(images["visible"])
    assert seen.any()
    np.testing.assert_allclose(images["visible"][seen].min(), 1.7, atol=0.05)
    assert np.all(np.isinf(images["masked"]))


def test_masked_mode_keeps_the_obstacle_around_the_neighbour():
    starts = [[0.0, 0.0, 2.0], [1.5, 0.0, 2.0]]
    world = make([wall_box(x=4.0, half_width=3.0), far_box()], starts, [10.0, 0.0, 2.0])
    cfg_m = with_settings(CFG, drone_visibility="masked")
    state = depth_perception.init(PARAMS, cfg_m, world, jax.random.PRNGKey(0))
    masked = np.asarray(
        depth_perception.depth_images(cfg_m, world, state, world.starts, physics=RADIUS_03)[0]
    )
    clean = np.asarray(depth_perception.depth_images(CFG, world, state, world.starts)[0])
    hidden = np.isinf(masked) & np.isfinite(clean)
    assert 0 < hidden.sum() < 0.2 * hidden.size  # only the pixels behind the neighbour
    keep = np.isfinite(masked)
    np.testing.assert_array_equal(masked[keep], clean[keep])


def test_warm_start_equals_cold_start():
    rng = np.random.default_rng(0)
    shape = (12, 10, 6)
    free_old = rng.random(shape) > 0.3
    free_new = free_old | (rng.random(shape) > 0.8)  # only gained free cells
    seed_old = np.full(shape, np.inf, np.float32)
    seed_old[0, :, :] = np.where(free_old[0], np.arange(10)[:, None] * 0.5 + 3.0, np.inf)
    seed_new = np.where(free_new[0], np.arange(10)[:, None] * 0.5 + 3.0, np.inf)
    seed_new = np.concatenate([seed_new[None], np.full((11, 10, 6), np.inf)], 0)
    seed_new = seed_new.astype(np.float32)
    inf = jnp.full(shape, jnp.inf)
    old, conv, _ = depth_perception.plan_distance(
        jnp.asarray(free_old), jnp.asarray(seed_old), inf, 32
    )
    assert bool(conv)
    cold, _, r_cold = depth_perception.plan_distance(
        jnp.asarray(free_new), jnp.asarray(seed_new), inf, 32
    )
    warm, conv, r_warm = depth_perception.plan_distance(
        jnp.asarray(free_new), jnp.asarray(seed_new), old, 32
    )
    assert bool(conv)
    np.testing.assert_array_equal(np.asarray(warm), np.asarray(cold))
    assert int(r_warm) <= int(r_cold)


def test_inflation_is_conservative_and_tight():
    rng = np.random.default_rng(1)
    occ = rng.random((10, 10, 8)) > 0.97
    cell = 0.5
    for delta in (0.5, 0.8):
        blocked = np.asarray(
            depth_perception.blocked_cells(jnp.asarray(occ), jnp.float32(delta), cell, 2)
        )
        occ_idx = np.argwhere(occ)
        for c in itertools.product(range(10), range(10), range(8)):
            gap = np.maximum(np.abs(occ_idx - np.asarray(c)) - 1, 0) * cell  # cube-cube
            d = np.sqrt((gap**2).sum(-1)).min()
            assert blocked[c] == (d < delta - 0.01 * cell), (c, d, delta)


def test_batch_equals_one_at_a_time():
    worlds = [
        make([wall_box(), far_box()], STARTS, [6.0, 0.0, 2.0]),
        make([wall_box(x=3.0, half_width=1.0), far_box()], STARTS, [8.0, 1.0, 2.5]),
    ]
    batched = jax.vmap(lambda w: _update(w, w.starts, jax.random.PRNGKey(0)))(
        world_lib.stack_worlds(worlds)
    )
    for i, w in enumerate(worlds):
        alone = update_once(w)
        for a, b in zip(
            jax.tree_util.tree_leaves(alone), jax.tree_util.tree_leaves(batched), strict=True
        ):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b[i]), rtol=1e-6, atol=1e-6)


def test_rollout_with_depth_perception_runs():
    world = make([wall_box(x=4.0), far_box()], STARTS, [8.0, 0.0, 2.0])
    traj = jax.jit(sim.rollout, static_argnums=1)(PARAMS, CFG, world, jax.random.PRNGKey(3))
    assert np.all(np.isfinite(np.asarray(traj.pos)))
    assert np.all(np.isfinite(np.asarray(traj.w1)))
    assert bool(traj.planner_converged)
    moved = np.linalg.norm(np.asarray(traj.pos[-1] - world.starts), axis=-1)
    assert np.all(moved > 0.2)


def test_config_validation():
    validate_config(CFG)
    for field, bad in [("drone_visibility", "ghost"), ("heading", "up"), ("map_shape", (2, 8, 8)),
                       ("heading_gain", 0.0), ("recenter_margin", -1)]:  # fmt: skip
        with pytest.raises(ValueError, match=field):
            validate_config(with_settings(CFG, **{field: bad}))


def test_camera_follows_a_rigid_body_attitude():
    """With body rotations the camera is body-fixed: a drone turned to face +y does not map the
    wall 2.5 m ahead in +x, one facing +x does, and the stored yaw is the body's."""
    world = make([wall_box(), far_box()], STARTS, [6.0, 0.0, 2.0])
    key = jax.random.PRNGKey(0)
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    facing_y = jnp.asarray([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], jnp.float32)
    rots = jnp.stack([facing_y, jnp.eye(3)])

    @jax.jit
    def go(rot):
        state = depth_perception.init(PARAMS, CFG, world, key)
        return depth_perception.update(
            PARAMS, CFG, world, state, world.starts, jnp.zeros((2, 3)), key, rot
        )

    state, _, _ = go(rots)
    walls = np.asarray(state.log_odds) > 0
    x_cells = np.asarray(state.origin)[:, 0:1] + (np.arange(CFG.depth.map_shape[0]) + 0.5) * 0.5
    in_wall = (x_cells > 2.0) & (x_cells < 3.3)  # cells covering the wall's x extent
    assert not walls[0][in_wall[0]].any()  # drone 0 looks along +y, away from the wall
    assert walls[1][in_wall[1]].any()  # drone 1 looks along +x, at it
    np.testing.assert_allclose(float(state.yaw[0]), np.pi / 2, atol=1e-5)
    assert float(state.yaw[1]) == pytest.approx(0.0, abs=1e-6)
