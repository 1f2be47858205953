"""Contact with obstacles (collision_response = "contact"): stop at the surface, slide along it.

References: the point mass's closed-form first-order response, the walls' analytic positions,
and geometry.np_signed_distance (NumPy, float64) for the clearance of whole flights.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import contact, geometry, metrics, scenarios, sim
from goflock_jax import world as world_lib
from goflock_jax.dynamics import make_dynamics, point_mass_step
from goflock_jax.experiment import world_seed
from goflock_jax.params import make_config, make_params, validate_config, with_settings
from goflock_jax.physics import make_physics, validate_physics
from goflock_jax.types import replace

R = 0.15  # Config.drone_radius
DT, T_V, A_MAX = 1.0 / 30.0, 0.3, 6.0  # the point mass's defaults
BOUNDS = [[0.0, -10.0, 0.0], [10.0, 10.0, 6.0]]
WALL = {"center": [5.0, 0.0, 3.0], "size": [1.0, 20.0, 20.0]}  # its face at x = 4.5


def _world(**obstacles):
    return world_lib.make_world(bounds=BOUNDS, starts=[[3.0, 0.0, 3.0]], goal=[9.0, 0.0, 3.0],
                                **obstacles)  # fmt: skip


@jax.jit
def _fly(world, start, v_cmd, key):
    """One point-mass drone under a constant command for 120 ticks, contact after each."""
    del key
    pos = start[None].astype(jnp.float32)

    def tick(c, _):
        pos, vel, surf = c
        p, v = point_mass_step(pos, vel, v_cmd[None], DT, T_V, A_MAX)
        p, v = contact.project(surf, p, v, R)
        return (p, v, contact.surface(world, p)), (p[0], v[0])

    c0 = (pos, jnp.zeros_like(pos), contact.surface(world, pos))
    _, (pos, vel) = jax.lax.scan(tick, c0, None, length=120)
    return pos, vel


def fly(world, start, v_cmd):
    pos, vel = _fly(world, jnp.asarray(start), jnp.asarray(v_cmd, jnp.float32), None)
    return np.asarray(pos, np.float64), np.asarray(vel, np.float64)


def free_response(v_cmd, ticks):
    """Closed form of the unsaturated tick: v_k = v_cmd (1 - q^k), q = 1 - dt/T_v, and the
    trapezoidal position x_k = dt Σ_{j<k} (v_j + v_{j+1}) / 2."""
    k = np.arange(ticks + 1)[:, None]
    v = np.asarray(v_cmd)[None] * (1.0 - (1.0 - DT / T_V) ** k)
    x = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (v[:-1] + v[1:]) * DT, axis=0)])
    return x[1:], v[1:]


def test_drone_pushed_into_a_wall_stops_at_its_surface_and_slides_with_the_free_response():
    v_cmd = [1.0, 0.5, 0.0]  # |accel| <= |v_cmd| / T_v = 3.7 < A_MAX: never saturated
    pos, vel = fly(_world(boxes=[WALL]), [3.0, 0.0, 3.0], v_cmd)
    x_free, v_free = free_response(v_cmd, len(pos))
    touching = x_free[:, 0] + 3.0 >= 4.5 - R
    assert 20 < np.argmax(touching) < 100  # the drone reaches the wall mid-flight
    # before the wall: the free flight; from the touch on: centre at distance r from the face
    np.testing.assert_allclose(pos[~touching, 0], 3.0 + x_free[~touching, 0], atol=1e-5)
    np.testing.assert_allclose(pos[touching, 0], 4.5 - R, atol=1e-5)
    np.testing.assert_allclose(vel[touching, 0], 0.0, atol=1e-6)
    # along the wall: the free first-order response, untouched by the contact
    np.testing.assert_allclose(pos[:, 1], x_free[:, 1], atol=1e-5)
    np.testing.assert_allclose(vel[:, 1], v_free[:, 1], atol=1e-6)
    t = DT * np.arange(1, len(pos) + 1)
    np.testing.assert_allclose(vel[:, 1], 0.5 * (1 - np.exp(-t / T_V)), atol=0.5 * 0.06)
    np.testing.assert_allclose(pos[:, 2], 3.0, atol=1e-6)


def test_yawed_wall_stops_the_drone_at_distance_r_along_its_normal():
    yaw = 0.4
    pos, vel = fly(_world(boxes=[{**WALL, "yaw": yaw}]), [3.0, 0.0, 3.0], [1.0, 0.0, 0.0])
    normal = np.array([-np.cos(yaw), -np.sin(yaw), 0.0])  # the face toward the drone
    face_distance = (pos - np.array(WALL["center"])) @ normal - 0.5
    assert face_distance[-1] == pytest.approx(R, abs=1e-5)
    assert face_distance.min() >= R - 1e-5
    assert abs(float(vel[-1] @ normal)) < 1e-5
    tangent = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    assert vel[-1] @ tangent < -0.3  # slides: the command's tangential part (-sin 0.4 m/s)


def test_drone_pushed_into_a_concave_corner_stops_at_distance_r_from_both_faces():
    corner = _world(boxes=[WALL, {"center": [0.0, 2.5, 3.0], "size": [9.0, 1.0, 20.0]}])
    pos, vel = fly(corner, [3.0, 0.0, 3.0], [1.0, 1.0, 0.0])
    np.testing.assert_allclose(pos[-1], [4.5 - R, 2.0 - R, 3.0], atol=1e-5)
    np.testing.assert_allclose(vel[-1], 0.0, atol=1e-5)
    assert geometry.np_signed_distance(corner, pos).min() >= R - 1e-5


@pytest.mark.parametrize(
    ("obstacles", "start_y"),
    [
        ({"cylinders": [{"center": [5.0, 0.0], "radius": 1.0, "z": [0.0, 10.0]}]}, 0.5),
        ({"ellipsoids": [{"center": [5.0, 0.0, 3.0], "radii": [1.0, 1.5, 2.0]}]}, 1.0),
        ({"boxes": [{"center": [5.5, 0.3, 3.0], "size": [1.0, 1.0, 20.0], "yaw": 0.7}]}, 0.5),
    ],
    ids=["cylinder", "ellipsoid", "box-edge"],
)
def test_drone_slides_around_a_convex_obstacle_never_closer_than_r(obstacles, start_y):
    world = _world(**obstacles)
    pos, vel = fly(world, [3.0, start_y, 3.0], [1.0, 0.0, 0.0])
    clearance = geometry.np_signed_distance(world, pos)
    assert clearance.min() >= R - 1e-4
    assert clearance.min() < R + 0.01  # it touched
    assert pos[-1, 0] > 5.0  # and went on around it
    assert np.all(np.isfinite(vel))


def test_contact_gradients_are_finite_and_carry_the_tangential_command():
    world = _world(boxes=[WALL])

    def final_y(v):
        pos, _ = _fly(world, jnp.array([3.0, 0.0, 3.0]), jnp.stack([1.0, v, 0.0]), None)
        return pos[-1, 1], pos[-1, 0]

    (y, x), (dy, dx) = jax.jvp(final_y, (jnp.float32(0.5),), (jnp.float32(1.0),))
    grad = jax.grad(lambda v: final_y(v)[0] + final_y(v)[1])(jnp.float32(0.5))
    x_free, _ = free_response([1.0, 1.0, 0.0], 120)
    assert float(dy) == pytest.approx(x_free[-1, 1], rel=1e-4)  # y is linear in v_cmd's y
    assert float(dx) == pytest.approx(0.0, abs=1e-6)  # x is held by the wall
    assert np.isfinite(float(grad))


def test_surface_normals_are_finite_for_a_centre_exactly_on_a_face_or_far_away():
    world = _world(boxes=[WALL], cylinders=[{"center": [5.0, 5.0], "radius": 1.0, "z": [0, 9]}],
                   capacity=(2, 2, 1))  # fmt: skip
    pos = jnp.array([[4.5, 0.0, 3.0], [100.0, 0.0, 3.0]], jnp.float32)
    surf = contact.surface(world, pos)
    assert np.all(np.isfinite(np.asarray(surf.normal)))
    np.testing.assert_array_equal(np.asarray(surf.normal)[0, 0], 0.0)  # on the face: skipped
    grad = jax.grad(lambda p: jnp.sum(contact.surface(world, p).normal ** 2))(pos)
    assert np.all(np.isfinite(np.asarray(grad)))


# --- the simulator ---------------------------------------------------------------------------

SMALL = make_config(grid_shape=(24, 16, 6), grid_cell=1.0, t_max=6.0,
                            n_neighbours=2, path_steps=24, controller="baseline",
                            baseline_eq5=False)  # fmt: skip


# no eq. 4 repulsion (φo = 0): the drones follow w1 around the box and cut into its corner
PARAMS = make_params(phi_o=0.0)


def small_world():
    return world_lib.make_world(
        boxes=[{"center": [10.0, 0.0, 0.0], "size": [1.0, 6.0, 100.0]}],
        bounds=[[0.0, -8.0, 0.0], [24.0, 8.0, 6.0]],
        starts=[[5.0, -1.0, 3.0], [5.0, 1.0, 3.0], [3.5, 0.0, 3.0]],
        goal=[21.0, 0.0, 3.0],
    )


@pytest.fixture(scope="module")
def responses():
    world, key = small_world(), jax.random.PRNGKey(0)
    out = {}
    for response in ("stop", "pass", "contact"):
        cfg = with_settings(SMALL, collision_response=response)
        out[response] = (cfg, sim.rollout(PARAMS, cfg, world, key))
    return world, out


def test_stop_ends_at_the_collision_pass_flies_through_contact_keeps_out(responses):
    world, out = responses
    clearance = {
        r: geometry.np_signed_distance(world, np.asarray(t.pos).reshape(-1, 3)).min()
        for r, (_, t) in out.items()
    }
    stop, passed, touched = (out[r][1] for r in ("stop", "pass", "contact"))
    assert not bool(stop.active[-1]) and bool(passed.active[-1]) and bool(touched.active[-1])
    assert clearance["pass"] < 0.0  # a point mass flies through the box
    assert clearance["contact"] >= R - 1e-4
    for response, (cfg, traj) in out.items():
        m = metrics.run_metrics(cfg, traj, world.starts, world.goal)
        assert bool(m.obstacle_collision), response  # contact: a touch is a collision
    assert float(np.min(np.asarray(touched.min_obstacle))) == pytest.approx(
        clearance["contact"], abs=1e-5
    )


def test_contact_rollout_scan_equals_rollout_and_has_finite_gain_gradients(responses):
    world, out = responses
    cfg, traj = out["contact"]
    scan = sim.rollout_scan(PARAMS, cfg, world, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(scan.pos), np.asarray(traj.pos))
    smooth = with_settings(cfg, smooth_temperature=0.25)

    def loss(params):
        t = sim.rollout_scan(params, smooth, world, jax.random.PRNGKey(0))
        return jnp.mean(jnp.sum((t.pos[-1] - world.goal) ** 2, -1))

    grads = jax.jit(jax.grad(loss))(make_params(beta=0.05))
    values = np.array([float(v) for v in dataclasses.asdict(grads).values()])
    assert np.all(np.isfinite(values)) and np.any(values != 0.0)


def test_contact_needs_drone_radius_below_collision_radius():
    with pytest.raises(ValueError, match="drone_radius"):
        validate_physics(make_physics(drone_radius=0.3), make_config(collision_response="contact"))
    with pytest.raises(ValueError, match=r"collision_response.*allowed.*'contact'"):
        validate_config(make_config(collision_response="bounce"))
    with pytest.raises(ValueError, match="replaced by Config.collision_response"):
        make_config(stop_on_collision=False)


# --- rigid bodies: the quadrotor twin (contact.project) and MJX (MuJoCo's contacts) ---------


def fly_rigid(dynamics: str, ticks: int = 120):
    """One rigid-body drone under v_cmd = (1, 0.5, 0) m/s toward the wall of `fly`."""
    world = _world(boxes=[WALL], capacity=(2, 1, 1))  # a padded box: parked as a MuJoCo geom
    cfg = make_config(dynamics=dynamics, collision_response="contact")
    v_cmd = jnp.array([[1.0, 0.5, 0.0]])

    @jax.jit
    def run(world):
        dyn = make_dynamics(cfg, world)

        def tick(c, _):
            state, surf = c
            state = dyn.step(state, v_cmd, None)
            if dynamics != "mjx":
                pos, vel = contact.project(surf, state.pos, state.vel, R)
                state = replace(state, pos=pos, vel=vel)
            return (state, contact.surface(world, state.pos)), (state.pos[0], state.vel[0])

        c0 = (dyn.init(world.starts), contact.surface(world, world.starts))
        return jax.lax.scan(tick, c0, None, length=ticks)[1]

    pos, vel = run(world)
    return np.asarray(pos, np.float64), np.asarray(vel, np.float64)


@pytest.mark.parametrize("dynamics", ["quadrotor", pytest.param("mjx", marks=pytest.mark.slow)])
def test_rigid_body_pushed_into_a_wall_stops_at_the_point_mass_answer_and_slides(dynamics):
    pos, vel = fly_rigid(dynamics)
    pm_pos, pm_vel = fly(_world(boxes=[WALL]), [3.0, 0.0, 3.0], [1.0, 0.5, 0.0])
    # the point mass: centre r from the face, at rest along the normal, sliding at ~0.5 m/s
    assert pm_pos[-1, 0] == pytest.approx(4.5 - R, abs=1e-5)
    # the projection is exact; MuJoCo's soft contact lets the sphere in by millimetres
    tol = 1e-5 if dynamics == "quadrotor" else 0.01
    assert pos[-30:, 0] == pytest.approx(pm_pos[-30:, 0], abs=min(tol, 2e-3))
    assert pos[:, 0].max() <= 4.5 - R + tol
    assert np.abs(vel[-30:, 0]).max() < 0.01
    # sliding: the tangential velocity converges to the command as the point mass's does, and
    # the distance slid differs only by the two models' transients
    assert vel[-1, 1] == pytest.approx(pm_vel[-1, 1], abs=0.02)
    assert pos[-1, 1] == pytest.approx(pm_pos[-1, 1], abs=0.15)
    assert np.abs(pos[:, 2] - 3.0).max() < 0.02  # it holds its altitude


# --- the paper's Baseline without eq. 5 in random pillar fields ------------------------------


@pytest.mark.slow
@pytest.mark.parametrize(("dynamics", "seeds", "t_max", "layout"), [
    ("point", (21, 22), 45.0, "random"),
    # MJX is slow on CPU: 12 s of world seed 2968811710 (run 0 of `goflock run`) in the lattice
    # field, where the flock reaches the first pillars by then
    ("mjx", (world_seed(0, 0),), 12.0, "lattice"),
])  # fmt: skip
def test_eq5_less_baseline_in_pillar_fields_never_enters_a_pillar_and_flies_on(
    dynamics, seeds, t_max, layout
):
    worlds = scenarios.scenario_batch("pillars", seeds, layout=layout)
    cfg = make_config(controller="baseline", baseline_eq5=False, collision_response="contact",
        dynamics=dynamics, t_max=t_max,
        grid_shape=geometry.grid_shape_for_bounds(scenarios.SCENARIO_BOUNDS["pillars"]),
    )  # fmt: skip
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(len(seeds))])  # no noise: unused
    traj = sim.batch_rollout(make_params(), cfg, worlds, keys)
    m = metrics.batch_run_metrics(cfg, traj, worlds.starts, worlds.goal)
    soft = 0.0 if dynamics == "point" else 0.02  # MuJoCo's soft contact: millimetres in
    clearance = []
    for i in range(len(seeds)):
        world = world_lib.world_at(worlds, i)
        pos = np.asarray(traj.pos[i]).reshape(-1, 3)
        clearance.append(geometry.np_signed_distance(world, pos).min())
        assert clearance[-1] >= R - 1e-4 - soft
        # the run ends only at the goal or the time limit, never at a collision
        assert bool(m.arrived[i]) or bool(traj.active[i, -1])
    assert min(clearance) < R + 0.01  # the Baseline does push into the pillars: a touch ...
    assert np.all(np.asarray(m.obstacle_collision)[np.array(clearance) < R + 0.01])  # counted
