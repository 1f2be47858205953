"""Property tests (hypothesis): random and malformed world documents give a valid world or a
ValueError naming the field; the APF, the known-map perception (planner, waypoints), the depth
raycast and the metrics give finite values and gradients on degenerate inputs (coincident
agents, an agent on an obstacle's surface, zero velocity, a goal on the bounds).

Shapes are fixed per test so each jitted function compiles once; the inputs are drawn from a
coarse lattice so that the degenerate cases (exact coincidences) are frequent."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from goflock_jax import geometry, metrics, numerics, perception, registry
from goflock_jax import raycast_depth as rd
from goflock_jax import world as world_lib
from goflock_jax.params import CONTROLLERS, make_config, make_params
from goflock_jax.types import Percept, Trajectory

SETTINGS = settings(
    max_examples=40, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)  # fmt: skip

# ---------------------------------------------------------------------------------------------
# World documents

FIELD_WORDS = ("bounds", "boxes", "cylinders", "ellipsoids", "starts", "goal", "world file",
               "World.")  # fmt: skip
junk = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**400), 10**400) | st.floats()
    | st.text(max_size=3),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                 max_size=3),
    max_leaves=6,
)  # fmt: skip
coord = st.floats(-30, 30)
vec3 = st.lists(coord, min_size=3, max_size=3)
positive3 = st.lists(st.floats(0.05, 8), min_size=3, max_size=3)
document = st.fixed_dictionaries(
    {
        "bounds": st.tuples(vec3, vec3).map(
            lambda ab: [np.minimum(*ab).tolist(), (np.maximum(*ab) + 1).tolist()]
        ),
        "starts": st.lists(vec3, min_size=1, max_size=4),
        "goal": vec3,
    },
    optional={
        "boxes": st.lists(st.fixed_dictionaries({"center": vec3, "size": positive3},
                                                optional={"yaw": st.floats(-4, 4)}), max_size=3),
        "cylinders": st.lists(st.fixed_dictionaries({
            "center": st.lists(coord, min_size=2, max_size=2), "radius": st.floats(0.05, 4),
            "z": st.tuples(coord, coord).map(sorted).map(lambda z: [z[0], z[1] + 0.5])}),
            max_size=2),
        "ellipsoids": st.lists(st.fixed_dictionaries({"center": vec3, "radii": positive3}),
                               max_size=2),
    },
)  # fmt: skip


def _paths(doc, prefix=()):
    """Every (path) to a value inside a JSON-like document."""
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, (*prefix, i))


def _mutate(doc, path, how, value):
    if not path:
        return value if how != "delete" else {}
    parent = doc
    for p in path[:-1]:
        parent = parent[p]
    if how == "delete":
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return doc


def _check_document(doc):
    try:
        w = world_lib.world_from_dict(doc)
        world_lib.validate_world(w)
    except ValueError as err:
        assert any(word in str(err) for word in FIELD_WORDS), str(err)
        return None
    for leaf in jax.tree_util.tree_leaves(w):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    return w


@SETTINGS
@given(document)
def test_random_world_documents_are_a_world_or_a_named_error(doc):
    w = _check_document(json.loads(json.dumps(doc)))
    if w is not None:  # a valid world round-trips through its file format
        again = world_lib.world_from_dict(world_lib.world_to_dict(w))
        np.testing.assert_array_equal(np.asarray(again.starts), np.asarray(w.starts))


@settings(SETTINGS, max_examples=150)
@given(document, st.data())
def test_malformed_world_documents_are_a_named_error(doc, data):
    paths = list(_paths(doc))
    path = data.draw(st.sampled_from(paths))
    how = data.draw(st.sampled_from(["replace", "delete"] if path else ["replace"]))
    doc = _mutate(doc, path, how, data.draw(junk))
    _check_document(doc)


def test_load_world_names_the_field_of_a_bad_file(tmp_path):
    path = tmp_path / "w.json"
    path.write_text('{"bounds": [[0,0,0],[1,1,1]], "starts": [[0.5,0.5,1e400]], "goal": [1,1,1]}')
    with pytest.raises(ValueError, match=r"starts\[0\]"):
        world_lib.load_world(path)
    big = "1" + "0" * 400  # an integer beyond float range
    path.write_text(
        '{"bounds": [[0,0,0],[1,1,1]], "starts": [[0.5,0.5,' + big + ']], "goal": [1,1,1]}'
    )
    with pytest.raises(ValueError, match=r"starts\[0\]"):
        world_lib.load_world(path)


# ---------------------------------------------------------------------------------------------
# APF

M = 4
LATTICE = st.sampled_from([0.0, 0.5, 1.0])
points = st.lists(st.tuples(LATTICE, LATTICE, LATTICE), min_size=M, max_size=M)
gain = st.one_of(st.just(0.0), st.floats(1e-3, 1e3))
positive_gain = st.floats(1e-3, 1e3)


@st.composite
def gains(draw):
    tau = draw(st.floats(0.05, 20))
    return make_params(
        phi_n=draw(gain), phi_g=draw(positive_gain), phi_o=draw(gain), tau=tau,
        sigma_s=draw(st.floats(1e-3, 10)), beta=draw(st.floats(0, 0.999)) * tau,
        phi_max=draw(positive_gain), delta=draw(st.floats(0, 2)),
    )  # fmt: skip


def _finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree_util.tree_leaves(tree))


def _apf_value_and_grads(controller, temperature):
    cfg = make_config(controller=controller, n_neighbours=M - 1, smooth_temperature=temperature)

    def speed2(params, pos, vel, percepts, goal):
        v = registry.flock_velocities(params, controller, M - 1, pos, vel, percepts, goal, cfg=cfg)
        return jnp.sum(v * v), v

    grad = jax.value_and_grad(speed2, argnums=(0, 1, 2), has_aux=True)
    return jax.jit(grad)


APF = {(c, t): _apf_value_and_grads(c, t) for c in CONTROLLERS for t in (0.0, 0.25)}


@SETTINGS
@given(
    gains(),
    points,
    points,
    points,
    points,
    st.lists(LATTICE, min_size=3, max_size=3),
    st.sampled_from(sorted(APF)),
    st.lists(st.booleans(), min_size=M, max_size=M),
)
def test_apf_is_finite_on_degenerate_inputs(params, pos, w1, w2, w3, goal, variant, visible):
    """Agents, waypoints, obstacle points and the goal on one lattice: coincident agents, an
    agent on its nearest obstacle point (w2 = p_i), w3 = w4, the goal at an agent, and
    velocities with zeros."""
    pos = jnp.asarray(pos, jnp.float32)
    vel = (pos - 0.5) * jnp.asarray([[1.0], [0.0], [-1.0], [0.0]])  # rows 1 and 3 at rest
    pts = [jnp.asarray(p, jnp.float32) for p in (w1, w2, w3)]
    percepts = Percept(w1=pts[0], w2=pts[1], w3=pts[2], w4=pts[2],
                       goal_visible=jnp.asarray(visible))  # fmt: skip
    (value, v), grads = APF[variant](params, pos, vel, percepts, jnp.asarray(goal, jnp.float32))
    assert _finite(v) and _finite(value), variant
    assert _finite(grads), variant
    speed = np.linalg.norm(np.asarray(v), axis=-1)
    assert np.all(speed <= float(params.phi_max) * (1 + 1e-5) + 1e-6)


# ---------------------------------------------------------------------------------------------
# Known-map perception (planner, line of sight, w1..w4) and the depth raycast

CELL = 1.0
BOUNDS = [[0.0, 0.0, 0.0], [12.0, 10.0, 6.0]]
P_CFG = make_config(grid_cell=CELL, grid_shape=(12, 10, 6), path_steps=16, segment_samples=8,
               n_neighbours=M - 1)  # fmt: skip
CAMERA = rd.Camera(width=8, height=6, max_primitives=None)


@st.composite
def scenes(draw):
    """A world of one box (random yaw), one cylinder, one ellipsoid; agents on obstacle
    surfaces, coincident, or anywhere; the goal sometimes on the bounds' faces or corners."""
    box = {
        "center": draw(st.tuples(st.floats(2, 10), st.floats(2, 8), st.floats(1, 5))),
        "size": draw(st.tuples(*[st.floats(0.3, 3)] * 3)),
        "yaw": draw(st.floats(-3, 3)),
    }
    cyl = {
        "center": draw(st.tuples(st.floats(1, 11), st.floats(1, 9))),
        "radius": draw(st.floats(0.2, 2)),
        "z": [-50.0, 50.0],
    }
    ell = {"center": draw(st.tuples(st.floats(1, 11), st.floats(1, 9), st.floats(1, 5))),
           "radii": draw(st.tuples(*[st.floats(0.3, 2)] * 3))}  # fmt: skip
    w = world_lib.make_world(boxes=[box], cylinders=[cyl], ellipsoids=[ell], bounds=BOUNDS,
                             starts=[[1.0, 1.0, 1.0]], goal=[11.0, 9.0, 5.0])  # fmt: skip
    lo, hi = np.asarray(BOUNDS)
    agents = []
    for _ in range(M):
        kind = draw(st.sampled_from(["surface", "copy", "free"]))
        p = np.array(draw(st.tuples(*[st.floats(0, 1)] * 3))) * (hi - lo) + lo
        if kind == "surface":  # the nearest obstacle point of a random point: on a surface
            p = np.asarray(geometry.nearest_obstacle_point(w, jnp.asarray(p, jnp.float32))[0])
        elif kind == "copy" and agents:
            p = agents[-1]
        agents.append(np.clip(p, lo, hi))
    goal = np.array(draw(st.tuples(*[st.floats(0, 1)] * 3))) * (hi - lo) + lo
    for axis in range(3):
        side = draw(st.sampled_from([None, 0, 1]))
        if side is not None:
            goal[axis] = (lo, hi)[side][axis]
    world = dataclasses.replace(w, goal=jnp.asarray(goal, jnp.float32))
    return world, jnp.asarray(np.stack(agents), jnp.float32)


@jax.jit
def _known_pipeline(params, world, pos):
    def speed2(pos):
        known = perception.build_known_map(params, P_CFG, world)
        percepts = perception.flock_percepts(P_CFG, world, known, pos)
        v = registry.flock_velocities(params, "goflock", M - 1, pos, jnp.zeros_like(pos), percepts,
                                 world.goal, cfg=P_CFG)  # fmt: skip
        return jnp.sum(v * v), (percepts, known.dist, v)

    return jax.value_and_grad(speed2, has_aux=True)(pos)


@SETTINGS
@given(gains(), scenes())
def test_known_map_perception_is_finite_on_degenerate_scenes(params, scene):
    world, pos = scene
    (value, (percepts, dist, v)), grad = _known_pipeline(params, world, pos)
    assert _finite((value, v, grad))
    assert _finite((percepts.w1, percepts.w2, percepts.w3, percepts.w4))
    d = np.asarray(dist)
    assert not np.any(np.isnan(d)) and np.all(d >= 0)  # +inf: unreachable cells


@jax.jit
def _render(world, position, yaw, pitch):
    rotation = rd.yaw_pitch_rotation(yaw, pitch)
    depth = rd.render_depth(world, CAMERA, position, rotation)
    points, valid = rd.depth_to_points(depth, CAMERA, position, rotation)
    return depth, points, valid


@SETTINGS
@given(scenes(), st.floats(-4, 4), st.floats(-1.4, 1.4), st.integers(0, M - 1))
def test_raycast_depth_has_no_nan(scene, yaw, pitch, which):
    """A camera anywhere, on an obstacle's surface included: each pixel is +inf (no valid
    depth) or in [near, far]; every back-projected point is finite."""
    world, pos = scene
    depth, points, valid = (np.asarray(x) for x in _render(world, pos[which], yaw, pitch))
    assert not np.any(np.isnan(depth))
    assert np.array_equal(valid, np.isfinite(depth))
    assert np.all(depth[valid] >= CAMERA.near) and np.all(depth[valid] <= CAMERA.far)
    assert np.all(np.isfinite(points))


# ---------------------------------------------------------------------------------------------
# Metrics

T = 6
M_CFG = make_config(nav_hz=30.0)


@jax.jit
def _metrics_and_grads(pos, vel, active, starts, goal):
    def scalars(pos, vel):
        traj = Trajectory(
            pos=pos, vel=vel, active=active,
            min_interagent=jax.vmap(lambda p: jnp.min(jnp.where(
                jnp.eye(M, dtype=bool), jnp.inf, numerics.safe_norm(p[:, None] - p[None]))))(pos),
            min_obstacle=jnp.ones(T), w1=pos, planner_converged=jnp.array(True),
        )  # fmt: skip
        m = metrics.run_metrics(M_CFG, traj, starts, goal)
        return m.D + m.CS + m.AV, m

    return jax.value_and_grad(scalars, argnums=(0, 1), has_aux=True)(pos, vel)


@SETTINGS
@given(
    st.lists(points, min_size=T, max_size=T),
    st.lists(points, min_size=T, max_size=T),
    st.integers(1, T),
    points,
    st.lists(LATTICE, min_size=3, max_size=3),
)
def test_metrics_are_finite_on_degenerate_trajectories(pos, vel, n_active, starts, goal):
    """Coincident agents, agents at rest (zero velocities, so CS(t) is undefined), a flock at
    the goal from its first tick, a single active tick."""
    pos = jnp.asarray(pos, jnp.float32)
    vel = jnp.asarray(vel, jnp.float32) - 0.5  # the lattice's middle is at rest
    active = jnp.arange(T) < n_active
    (value, m), grads = _metrics_and_grads(pos, vel, active, jnp.asarray(starts, jnp.float32),
                                           jnp.asarray(goal, jnp.float32))  # fmt: skip
    assert _finite((value, grads, m.D, m.CS, m.AV, m.duration, m.min_obstacle))
    assert math.isfinite(float(m.time_to_goal)) == bool(m.arrived)
    assert not math.isnan(float(m.min_interagent))
