"""Tests of goflock_jax.quadrotor: MJX against MuJoCo's C library, the controller's responses,
the JAX twin against MJX, batching, recompilation and gradients.

Compiles are shared through module fixtures with fixed shapes (one MJX single step, one MJX tick
for three drones, one twin tick for three drones) to keep the default run short on CPU.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from goflock_jax import quadrotor

NAV_DT = 1.0 / 30.0
PHYSICS_HZ = 300.0
M = 3  # drones in the shared compiled ticks
START = np.array([[0.0, 0.0, 1.0], [5.0, 0.0, 1.0], [0.0, 5.0, 1.0]], np.float32)
# JAX twin vs MJX over 5 s of varied commands (docs/quadrotor.md; measured ~2e-6)
TWIN_POS_TOL = 1e-4  # m
TWIN_VEL_TOL = 1e-4  # m/s
TWIN_ROT_TOL = 1e-4  # max |ΔR| entry
TWIN_OMEGA_TOL = 1e-3  # rad/s


# --------------------------------------------------------------------------------------------
# shared compiled functions
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dyn():
    """Both plants at 30 Hz / 300 Hz, step functions jitted once for M drones."""
    out = {}
    for kind in quadrotor.KINDS:
        d = quadrotor.make_quadrotor_dynamics(kind, NAV_DT, PHYSICS_HZ)
        out[kind] = (d, jax.jit(d.step_fn))
    return out


def rollout(dyn, kind, v_seq, yaw_seq=None, start=START):
    """Python loop of jitted ticks; returns stacked states (leaves [T, M, ...]). The yaw command
    is always passed (zeros by default) so that every call shares one compile."""
    d, step = dyn[kind]
    s = d.init_fn(jnp.asarray(start))
    if yaw_seq is None:
        yaw_seq = np.zeros(np.shape(v_seq)[:2], np.float32)
    states = []
    for k in range(len(v_seq)):
        s = step(s, jnp.asarray(v_seq[k], jnp.float32), jnp.asarray(yaw_seq[k], jnp.float32))
        states.append(s)
    return jax.tree_util.tree_map(lambda *x: np.stack(x), *states)


@pytest.fixture(scope="module")
def step_runs(dyn):
    """5 s from hover: drone 0 hovers, drone 1 steps to 1 m/s along x, drone 2 along z."""
    v = np.zeros((150, M, 3), np.float32)
    v[:, 1, 0] = 1.0
    v[:, 2, 2] = 1.0
    return {kind: rollout(dyn, kind, v) for kind in quadrotor.KINDS}


def varied_commands(n_ticks=150, seed=0):
    """A varied command sequence: piecewise-constant random velocities (|v| ≤ 2.5 m/s, changed
    every 0.5 s, including reversals that saturate the tilt) and yaw set-points."""
    rng = np.random.default_rng(seed)
    v = np.zeros((n_ticks, M, 3), np.float32)
    yaw = np.zeros((n_ticks, M), np.float32)
    for k0 in range(0, n_ticks, 15):
        v[k0 : k0 + 15] = rng.uniform(-2.5, 2.5, (M, 3)) * np.array([1, 1, 0.4])
        yaw[k0 : k0 + 15] = rng.uniform(-0.6, 0.6, M)
    return v, yaw


def step_metrics(t, v, target):
    """Rise time (10 → 90 %), overshoot (fraction of the step), steady error (mean |e| on the
    last 2 s) of a velocity step response starting from 0."""
    x = v / target
    t10 = t[np.argmax(x >= 0.1)]
    t90 = t[np.argmax(x >= 0.9)]
    overshoot = max(float(x.max()) - 1.0, 0.0)
    steady = float(np.abs(v[t >= t[-1] - 2.0] - target).mean())
    return t90 - t10, overshoot, steady


# --------------------------------------------------------------------------------------------
# model, parameters, validation
# --------------------------------------------------------------------------------------------


def test_model_parameters():
    m = quadrotor.load_mj_model()
    assert m.nq == 7 and m.nv == 6 and m.nu == 4 and m.nmat >= 1
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    p = quadrotor.params_from_model(m)
    assert 0.5 <= float(p.mass) <= 1.5
    assert float(4 * p.f_max) > 2.0 * float(p.mass) * 9.81  # thrust-to-weight above 2
    # the mixer inverts the allocation: hover thrust maps to four equal rotor thrusts
    hover = float(p.mass) * 9.81
    np.testing.assert_allclose(p.mixer @ jnp.array([hover, 0, 0, 0]), hover / 4, rtol=1e-6)
    assert quadrotor.load_mj_model(0.002).opt.timestep == 0.002


def test_validation():
    with pytest.raises(ValueError, match="unknown quadrotor dynamics"):
        quadrotor.make_quadrotor_dynamics("rotorcraft")
    with pytest.raises(ValueError, match="multiple of the navigation rate"):
        quadrotor.substeps_for(1 / 30, 500.0)
    assert quadrotor.substeps_for(1 / 30, 300.0) == 10
    assert quadrotor.substeps_for(0.02, 500.0) == 10
    with pytest.raises(ValueError, match="unknown controller gains"):
        quadrotor.params_from_model(kp=1.0)
    with pytest.raises(ValueError, match="positions must have shape"):
        quadrotor.quad_init(2, np.zeros((3, 3)))


def test_rotation_helpers():
    rng = np.random.default_rng(1)
    quat = rng.normal(size=(5, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    r = np.asarray(quadrotor.quat_to_rot(jnp.asarray(quat, jnp.float32)))
    for i in range(5):
        ref = np.zeros(9)
        mujoco.mju_quat2Mat(ref, quat[i])
        np.testing.assert_allclose(r[i], ref.reshape(3, 3), atol=1e-6)
    # quaternion integration equals MuJoCo's
    omega = rng.normal(size=3) * 3
    ref = quat[0].copy()
    mujoco.mju_quatIntegrate(ref, omega, 0.01)
    got = quadrotor._quat_integrate(
        jnp.asarray(quat[0], jnp.float32), jnp.asarray(omega, jnp.float32), 0.01
    )
    np.testing.assert_allclose(got, ref, atol=1e-6)


# --------------------------------------------------------------------------------------------
# MJX against MuJoCo's C library
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def single_mjx():
    """One jitted mjx.step of the single-drone model with a given ctrl, and the C model."""
    mj_model = quadrotor.load_mj_model(1.0 / PHYSICS_HZ)
    model = mjx.put_model(mj_model)

    @jax.jit
    def step(qpos, qvel, ctrl):
        d = mjx.make_data(model).replace(qpos=qpos, qvel=qvel, ctrl=ctrl)
        d = mjx.step(model, d)
        return d.qpos, d.qvel

    return mj_model, step


def _c_data(mj_model, start, omega=(0.0, 0.0, 0.0)):
    d = mujoco.MjData(mj_model)
    d.qpos[:3] = start
    d.qpos[3:] = [1, 0, 0, 0]
    d.qvel[3:] = omega
    return d


@pytest.mark.parametrize("mode", ["open_loop", "controller_from_c_state"])
def test_mjx_matches_c_mj_step(single_mjx, mode):
    """1 s at 300 Hz: MJX and mujoco.mj_step get the same motor commands at every step, either
    fixed open-loop thrusts or the controller evaluated on the C state; states agree to 1e-4."""
    mj_model, step = single_mjx
    p = quadrotor.params_from_model(mj_model)
    ctl = jax.jit(quadrotor.velocity_controller)
    dt = mj_model.opt.timestep
    d = _c_data(mj_model, [0.0, 0.0, 1.0], omega=[0.3, -0.2, 0.1])
    qpos, qvel = jnp.asarray(d.qpos, jnp.float32), jnp.asarray(d.qvel, jnp.float32)
    integ = jnp.zeros(3)
    hover = float(p.mass) * 9.81 / 4
    worst = 0.0
    for k in range(int(PHYSICS_HZ)):
        if mode == "open_loop":
            ctrl = np.array([hover + 0.02, hover - 0.01, hover + 0.015, hover - 0.005])
        else:
            v_cmd = jnp.array([1.0, -0.5, 0.3]) if k < 150 else jnp.array([-0.5, 1.0, 0.0])
            u = ctl(
                p,
                jnp.asarray(d.qvel[:3], jnp.float32),
                jnp.asarray(d.qpos[3:], jnp.float32),
                jnp.asarray(d.qvel[3:], jnp.float32),
                integ,
                v_cmd,
                jnp.float32(0.3),
                dt,
            )
            integ = u.integ
            ctrl = np.asarray(u.thrust, np.float64)
        d.ctrl[:] = ctrl
        mujoco.mj_step(mj_model, d)
        qpos, qvel = step(qpos, qvel, jnp.asarray(ctrl, jnp.float32))
        worst = max(
            worst,
            float(np.abs(np.asarray(qpos) - d.qpos).max()),
            float(np.abs(np.asarray(qvel) - d.qvel).max()),
        )
    print(f"MJX vs mj_step ({mode}), 1 s: max |difference| {worst:.2e}")
    assert worst < 1e-4, worst
    assert np.abs(d.qvel).max() > 0.2  # the test moved the drone


def test_mjx_tick_matches_c_closed_loop(dyn):
    """The whole mjx_step pipeline (controller inside the MJX substeps) against a C closed loop
    with the same controller evaluated on the C state, 30 ticks (1 s) for three drones."""
    d_mjx, step = dyn["mjx"]
    mj_model = quadrotor.load_mj_model(d_mjx.physics_dt)
    p = d_mjx.params
    ctl = jax.jit(jax.vmap(quadrotor.velocity_controller, in_axes=(None, 0, 0, 0, 0, 0, 0, None)))
    v_seq = np.zeros((30, M, 3), np.float32)
    v_seq[:, 0] = [1.0, 0.0, 0.0]
    v_seq[:15, 1] = [0.0, -1.0, 0.5]
    v_seq[15:, 1] = [1.5, 1.0, -0.5]
    v_seq[:, 2] = [-2.0, 2.0, 0.0]  # saturates the tilt
    c = [_c_data(mj_model, START[i]) for i in range(M)]
    integ = jnp.zeros((M, 3))
    s = d_mjx.init_fn(jnp.asarray(START))
    worst = 0.0
    for k in range(30):
        s = step(s, jnp.asarray(v_seq[k]), jnp.zeros(M))
        for _ in range(d_mjx.n_substeps):
            qpos = np.stack([ci.qpos for ci in c]).astype(np.float32)
            qvel = np.stack([ci.qvel for ci in c]).astype(np.float32)
            u = ctl(
                p,
                qvel[:, :3],
                qpos[:, 3:],
                qvel[:, 3:],
                integ,
                jnp.asarray(v_seq[k]),
                jnp.zeros(M),
                d_mjx.physics_dt,
            )
            integ = u.integ
            thrust = np.asarray(u.thrust, np.float64)
            for i in range(M):
                c[i].ctrl[:] = thrust[i]
                mujoco.mj_step(mj_model, c[i])
        for i in range(M):
            worst = max(
                worst,
                float(np.abs(np.asarray(s.pos[i]) - c[i].qpos[:3]).max()),
                float(np.abs(np.asarray(s.quat[i]) - c[i].qpos[3:]).max()),
                float(np.abs(np.asarray(s.vel[i]) - c[i].qvel[:3]).max()),
                float(np.abs(np.asarray(s.omega[i]) - c[i].qvel[3:]).max()),
            )
    print(f"mjx_step vs C closed loop, 1 s: max |difference| {worst:.2e}")
    assert worst < 1e-4, worst


# --------------------------------------------------------------------------------------------
# controller responses (both plants)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", quadrotor.KINDS)
def test_hover_holds_position(step_runs, kind):
    r = step_runs[kind]
    drift = np.linalg.norm(r.pos[:60, 0] - START[0], axis=-1).max()  # first 2 s
    assert drift < 0.01, drift
    assert np.abs(r.rot[:60, 0] - np.eye(3)).max() < 1e-3


@pytest.mark.parametrize("kind", quadrotor.KINDS)
@pytest.mark.parametrize("axis", [0, 2])
def test_velocity_step_response(step_runs, kind, axis):
    """1 m/s step from hover: rise time, overshoot < 20 %, steady error < 0.05 m/s, no
    sustained oscillation, small cross-axis coupling (figures in docs/quadrotor.md)."""
    r = step_runs[kind]
    drone = 1 if axis == 0 else 2
    t = np.arange(1, r.vel.shape[0] + 1) * NAV_DT
    v = r.vel[:, drone, axis]
    rise, overshoot, steady = step_metrics(t, v, 1.0)
    assert 0.2 < rise < 1.0, rise
    assert overshoot < 0.2, overshoot
    assert steady < 0.05, steady
    # no sustained oscillation: the last 2 s vary by less than 2 cm/s
    assert np.ptp(v[t >= t[-1] - 2.0]) < 0.02
    others = [a for a in range(3) if a != axis]
    assert np.abs(r.vel[:, drone, others]).max() < 0.05


@pytest.mark.parametrize("kind", quadrotor.KINDS)
def test_yaw_step(dyn, kind):
    """Yaw set-points 0.5, 1.0 and -2.0 rad from hover: reached within 2 s, small overshoot,
    the drone stays in place and level."""
    yaw_cmd = np.tile(np.array([0.5, 1.0, -2.0], np.float32), (60, 1))
    r = rollout(dyn, kind, np.zeros((60, M, 3), np.float32), yaw_cmd)
    yaw = np.arctan2(r.rot[..., 1, 0], r.rot[..., 0, 0])
    assert np.abs(yaw[-1] - yaw_cmd[-1]).max() < 0.01
    assert (np.abs(yaw - yaw_cmd) / np.abs(yaw_cmd[0])).min(axis=0).max() < 0.01
    assert (yaw / yaw_cmd).max() < 1.1  # overshoot below 10 %
    assert np.abs(r.pos - START).max() < 0.01
    assert r.rot[..., 2, 2].min() > 0.999


def test_perturbed_hover_recovers(dyn):
    """Start tilted 20° and spinning: level and still again within 2 s, no NaN."""
    d, step = dyn["quadrotor"]
    s = d.init_fn(jnp.asarray(START))
    tilt = math.radians(20.0)
    quat = jnp.array([math.cos(tilt / 2), math.sin(tilt / 2), 0.0, 0.0])
    s = quadrotor.replace(
        s, quat=jnp.tile(quat, (M, 1)), omega=jnp.tile(jnp.array([1.0, -1.0, 0.5]), (M, 1))
    )
    for _ in range(60):
        s = step(s, jnp.zeros((M, 3)), jnp.zeros(M))
    assert np.abs(np.asarray(s.rot) - np.eye(3)).max() < 1e-2
    assert np.abs(np.asarray(s.vel)).max() < 0.02


def test_integral_action_rejects_mass_mismatch():
    """Plant 15 % heavier than the controller believes, hover for 8 s: P-only (default) sinks at
    a steady rate, ki > 0 removes it; the integrator stays within i_max."""
    plant = quadrotor.params_from_model()
    plant = quadrotor.replace(plant, mass=plant.mass * 1.15, inertia=plant.inertia * 1.15)
    dt = 1.0 / PHYSICS_HZ

    @jax.jit
    def hover(ctrl_params):
        def body(c, _):
            pos, vel, quat, omega, integ = c
            u = quadrotor.velocity_controller(
                ctrl_params, vel, quat, omega, integ, jnp.zeros(3), jnp.float32(0.0), dt
            )
            b = quadrotor.rigid_body_step(plant, pos, vel, quat, omega, u.thrust, dt)
            return (b.pos, b.vel, b.quat, b.omega, u.integ), b.vel[2]

        c0 = (jnp.zeros(3), jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), jnp.zeros(3), jnp.zeros(3))
        c, vz = jax.lax.scan(body, c0, None, length=int(8 * PHYSICS_HZ))
        return vz, c[4]

    vz_p, _ = hover(quadrotor.params_from_model())
    vz_pi, integ = hover(quadrotor.params_from_model(ki=(0.5, 0.5, 2.0)))
    assert float(vz_p[-1]) < -0.2  # P-only: steady sink ≈ -0.15 g / kv_z = -0.37 m/s
    assert abs(float(vz_pi[-1])) < 0.02
    assert float(jnp.abs(integ).max()) <= float(quadrotor.GAIN_DEFAULTS["i_max"]) + 1e-6


@pytest.mark.parametrize("kind", quadrotor.KINDS)
def test_extreme_commands_stay_finite(dyn, kind):
    """Absurd commands saturate tilt, thrust and rates, never give NaN; tilt ≤ 35° + margin."""
    v = np.tile(np.array([[50.0, -50.0, 30.0], [-40.0, 10.0, -30.0], [0.0, 0.0, 0.0]]), (30, 1, 1))
    r = rollout(dyn, kind, v.astype(np.float32))
    for leaf in jax.tree_util.tree_leaves(r):
        assert np.isfinite(leaf).all()
    cos_tilt = r.rot[10:, :2, 2, 2]  # after the transient
    assert np.degrees(np.arccos(cos_tilt.min())) < 40.0
    assert (r.thrust >= 0).all() and (r.thrust <= 5.0 + 1e-6).all()


# --------------------------------------------------------------------------------------------
# the JAX twin against MJX
# --------------------------------------------------------------------------------------------


def test_twin_tracks_mjx(dyn):
    """5 s of varied velocity and yaw commands: the twin stays within the documented tolerance."""
    v, yaw_cmd = varied_commands()
    a = rollout(dyn, "mjx", v, yaw_cmd)
    b = rollout(dyn, "quadrotor", v, yaw_cmd)
    errs = [np.abs(x - y).max() for x, y in [(a.pos, b.pos), (a.vel, b.vel), (a.rot, b.rot)]]
    errs.append(np.abs(a.omega - b.omega).max())
    print("twin vs MJX, 5 s: max |Δpos| {:.1e} |Δvel| {:.1e} |ΔR| {:.1e} |Δω| {:.1e}".format(*errs))
    assert np.abs(a.pos - b.pos).max() < TWIN_POS_TOL
    assert np.abs(a.vel - b.vel).max() < TWIN_VEL_TOL
    assert np.abs(a.rot - b.rot).max() < TWIN_ROT_TOL
    assert np.abs(a.omega - b.omega).max() < TWIN_OMEGA_TOL
    assert np.abs(a.vel).max() > 1.5  # the commands did move the drones
    assert np.abs(a.rot[..., 2, 2]).min() < math.cos(math.radians(30))  # tilted hard at times


# --------------------------------------------------------------------------------------------
# batching, recompilation, gradients
# --------------------------------------------------------------------------------------------


def test_vmap_over_scenarios_equals_loop():
    d = quadrotor.make_quadrotor_dynamics("quadrotor", NAV_DT, PHYSICS_HZ)
    rng = np.random.default_rng(2)
    pos = jnp.asarray(rng.normal(size=(4, 2, 3)), jnp.float32)
    vel = jnp.asarray(rng.normal(size=(4, 2, 3)), jnp.float32)

    def run(p0, v):
        s = d.init_fn(p0)
        s = jax.lax.fori_loop(0, 5, lambda _, s: d.step_fn(s, v), s)
        return s

    batched = jax.jit(jax.vmap(run))(pos, vel)
    run_one = jax.jit(run)
    for i in range(4):
        one = run_one(pos[i], vel[i])
        np.testing.assert_allclose(batched.pos[i], one.pos, atol=1e-5)
        np.testing.assert_allclose(batched.quat[i], one.quat, atol=1e-5)


def test_second_call_does_not_recompile(dyn):
    d, _ = dyn["quadrotor"]
    traces = []

    def f(s, v):
        traces.append(1)
        return d.step_fn(s, v)

    g = jax.jit(f)
    s = d.init_fn(jnp.asarray(START))
    s = g(s, jnp.ones((M, 3)))
    s = g(s, 2 * jnp.ones((M, 3)))
    assert len(traces) == 1


def test_gradient_wrt_command_scale_matches_finite_differences():
    """d/ds of a short twin rollout's loss with v_cmd = s * v0 (smooth: no saturation)."""
    d = quadrotor.make_quadrotor_dynamics("quadrotor", NAV_DT, PHYSICS_HZ)
    v0 = jnp.array([[0.8, -0.3, 0.2], [0.1, 0.5, -0.2]])
    target = jnp.array([[0.3, 0.0, 1.0], [0.0, 0.3, 0.9]])

    def loss(scale):
        s = d.init_fn(jnp.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]))

        def body(s, _):
            s = d.step_fn(s, scale * v0)
            return s, jnp.sum((s.pos - target) ** 2)

        _, per_tick = jax.lax.scan(body, s, None, length=6)
        return jnp.sum(per_tick)

    grad = jax.jit(jax.grad(loss))
    lj = jax.jit(loss)
    s0, eps = 1.0, 1e-2
    g = float(grad(s0))
    fd = (float(lj(s0 + eps)) - float(lj(s0 - eps))) / (2 * eps)
    assert np.isfinite(g)
    assert abs(g - fd) < 1e-2 * abs(fd) + 1e-5, (g, fd)
    # at scale 0 the drones hover exactly (omega = 0, no horizontal thrust): the safe norms keep
    # the gradient finite there too
    assert np.isfinite(float(grad(0.0)))


# --------------------------------------------------------------------------------------------
# slow
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_mjx_gradient_matches_twin():
    """Gradient through mjx.step for the same loss as the twin's, a few ticks."""
    v0 = jnp.array([[0.8, -0.3, 0.2]])

    def make_loss(kind):
        d = quadrotor.make_quadrotor_dynamics(kind, NAV_DT, PHYSICS_HZ)

        def loss(scale):
            s = d.init_fn(jnp.array([[0.0, 0.0, 1.0]]))
            s = jax.lax.fori_loop(0, 3, lambda _, s: d.step_fn(s, scale * v0), s)
            return jnp.sum(s.pos**2)

        return loss

    g_mjx = float(jax.jit(jax.grad(make_loss("mjx")))(1.0))
    g_twin = float(jax.jit(jax.grad(make_loss("quadrotor")))(1.0))
    assert np.isfinite(g_mjx)
    assert abs(g_mjx - g_twin) < 1e-3 * abs(g_twin) + 1e-5


@pytest.mark.slow
@pytest.mark.parametrize("kind", quadrotor.KINDS)
def test_long_flight_vmapped_scan(kind):
    """60 s, 8 scenarios x 9 drones under lax.scan: finite, commands tracked."""
    d = quadrotor.make_quadrotor_dynamics(kind, NAV_DT, PHYSICS_HZ)
    rng = np.random.default_rng(3)
    v = jnp.asarray(rng.uniform(-2, 2, (8, 9, 3)), jnp.float32)

    def run(v):
        s = d.init_fn(jnp.zeros((9, 3)))
        s, _ = jax.lax.scan(lambda s, _: (d.step_fn(s, v), None), s, None, length=1800)
        return s

    s = jax.jit(jax.vmap(run))(v)
    assert all(np.isfinite(x).all() for x in jax.tree_util.tree_leaves(s))
    np.testing.assert_allclose(s.vel, v, atol=0.05)
