"""Reference controllers (baseline, mcguire, ablations, olfati-saber) vs hand-derived values."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import apf, controllers, registry
from goflock_jax.params import (
    CONTROLLERS,
    BaselineConfig,
    Config,
    make_config,
    make_params,
    validate_config,
    with_settings,
)
from goflock_jax.physics import make_physics
from goflock_jax.types import Percept

P = make_params(phi_max=100.0)  # φn=6, φg=6, φo=12, τ=3, σs=1.5, β=0.3; no clamping
FAR = (1e4, 1e4, 1e4)
GOAL = jnp.array([10.0, 0.0, 0.0])


def one_percept(w1=(5.0, 0, 0), w2=FAR, w3=FAR, w4=(0.0, 0, 0), goal_visible=False):
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return Percept(f(w1), f(w2), f(w3), f(w4), jnp.array(goal_visible))


def stack(percepts):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *percepts)


def view_of(pos, percepts, i=0, vel=None, k=None, goal=GOAL, cfg=None, physics=None):
    pos = jnp.asarray(pos, jnp.float32)
    m = pos.shape[0]
    k = min(m - 1, 3) if k is None else k
    vel = jnp.zeros_like(pos) if vel is None else jnp.asarray(vel, jnp.float32)
    nbrs = apf.nearest_neighbours(pos, i, k)
    return apf.AgentView(jnp.int32(i), pos, vel, stack(percepts), nbrs, goal, cfg, physics)


def law(name):
    return registry.CONTROLLER_FUNCTIONS[name]


def test_every_config_name_has_a_law():
    assert set(CONTROLLERS) == set(registry.CONTROLLER_FUNCTIONS)
    for name in CONTROLLERS:
        validate_config(make_config(controller=name))


def test_config_validation_of_controller_constants():
    with pytest.raises(ValueError, match="siphon_gain"):
        make_physics(siphon_gain=-1.0)
    with pytest.raises(ValueError, match="siphon_stuck_speed"):
        make_physics(siphon_stuck_speed=math.inf)
    with pytest.raises(ValueError, match="baseline_eq5"):
        validate_config(Config(baselines=BaselineConfig(baseline_eq5="yes")))


# --- Baseline -------------------------------------------------------------------------------


def test_baseline_equals_goflock_with_w1_goal_and_no_w3_w4():
    """Far from obstacles Baseline = GO-Flock with w1 = g, whatever w1/w3/w4 the planner has."""
    pos = [[0.0, 0, 0], [0, -1.0, 0], [0, 4.0, 0], [-5.0, 0, 0]]
    planner = one_percept(w1=(0.0, 7.0, 0), w3=(1.0, 0.5, 0), w4=(1.0, 0, 0))
    view = view_of(pos, [planner] * 4)
    got = law("baseline")(P, view)
    ref = apf.goflock_velocity(
        P, view.pos[0], view.pos[view.neighbours], one_percept(w1=GOAL, goal_visible=True), GOAL
    )
    np.testing.assert_allclose(got, ref, rtol=1e-6)
    # By hand: goal 6 x̂; neighbours: (0,-1): 6·2·(+ŷ) = 12ŷ; (0,4): 6·(-1)·(-ŷ) = 6ŷ;
    # (-5,0): 6·(-2)·(+x̂) = -12x̂.
    np.testing.assert_allclose(got, [-6.0, 18.0, 0.0], rtol=1e-5)


def test_baseline_keeps_w2_repulsion_and_eq5_along_w2():
    """Wall 1 m to +y (w2); neighbour 1 m to -y pushes +y toward the wall."""
    pos = [[0.0, 0, 0], [0, -1.0, 0]]
    pc = one_percept(w2=(0.0, 1.0, 0), w3=(1.0, 0.5, 0), w4=(1.0, 0, 0))
    # Default (Config.baselines.baseline_eq5): eq. 5 along p̂(i-w2) projects the neighbour's
    # ŷ push out;
    # goal 6x̂ + w2: 12·(0.5/1.5)·(-ŷ) = -4ŷ; w3/w4 ignored.
    v5 = law("baseline")(P, view_of(pos, [pc, pc]))
    np.testing.assert_allclose(v5, [6.0, -4.0, 0.0], rtol=1e-5, atol=1e-5)
    # Eq. 5 dropped with w3/w4: the neighbour's 12ŷ stays.
    cfg = make_config(baseline_eq5=False)
    v = law("baseline")(P, view_of(pos, [pc, pc], cfg=cfg))
    np.testing.assert_allclose(v, [6.0, 8.0, 0.0], rtol=1e-5)


def test_baseline_clamped():
    v = law("baseline")(make_params(), view_of([[0.0, 0, 0], [0, -1.0, 0]], [one_percept()] * 2))
    assert float(jnp.linalg.norm(v)) == pytest.approx(2.0, rel=1e-5)


# --- Ablations ------------------------------------------------------------------------------

# Agent at 0, target w1 5 m ahead (+x), neighbour 1 m behind-left at (-0, -1), obstacle w2 1 m
# to +y, w3 0.5 m off the path (w4 = (1,0,0), w3 = (1, 0.5, 0)).
ABL_POS = [[0.0, 0, 0], [0.0, -1.0, 0]]
ABL_PC = one_percept(w1=(5.0, 0, 0), w2=(0.0, 1.0, 0), w3=(1.0, 0.5, 0), w4=(1.0, 0, 0))


def test_ablations_differ_exactly_in_their_terms():
    view = view_of(ABL_POS, [ABL_PC] * 2)
    goal = np.array([6.0, 0, 0])  # w1 at 5 m: φg-capped
    nbr = np.array([0.0, 12.0, 0])  # 6·(3-1) along p̂(i-j) = +ŷ
    w2_push = np.array([0.0, -4.0, 0])  # 12·0.5/1.5 along p̂(i-w2) = -ŷ
    w34_push = np.array([0.0, -8.0, 0])  # 12·1/1.5 along p̂(w4-w3) = -ŷ
    # goflock: eq. 5 removes the ŷ neighbour push; both eq. 4 terms act.
    np.testing.assert_allclose(law("goflock")(P, view), goal + w2_push + w34_push, atol=1e-5)
    # mode 1: no eq. 4, no eq. 5.
    np.testing.assert_allclose(law("ablation-1")(P, view), goal + nbr, atol=1e-5)
    # mode 2: eq. 4's w2 term, eq. 5 along p̂(i-w2) = -ŷ (removes the ŷ push).
    np.testing.assert_allclose(law("ablation-2")(P, view), goal + w2_push, atol=1e-5)
    # mode 3: eq. 4's w3/w4 term, eq. 5 along p̂(w4-w3).
    np.testing.assert_allclose(law("ablation-3")(P, view), goal + w34_push, atol=1e-5)


def test_ablation2_projects_along_i_minus_w2_not_w4_minus_w3():
    """w2 at 45° (x and y), neighbour push along +y: mode 2 keeps only the part ⟂ (1,1)/√2."""
    pc = one_percept(w1=(5.0, 0, 0), w2=(0.5, 0.5, 0), w3=(1.0, 0.5, 0), w4=(1.0, 0, 0))
    view = view_of(ABL_POS, [pc] * 2)
    d2 = math.hypot(0.5, 0.5)
    push = 12.0 * (1.5 - d2) / 1.5 * np.array([-1.0, -1.0, 0]) / math.sqrt(2)
    nbr_tilde = np.array([-6.0, 6.0, 0])  # 12ŷ minus its component along (1,1)/√2
    np.testing.assert_allclose(
        law("ablation-2")(P, view), np.array([6.0, 0, 0]) + push + nbr_tilde, atol=1e-4
    )
    # No obstacle within σs: mode 2 leaves the neighbour term alone.
    far = one_percept(w1=(5.0, 0, 0), w3=(1.0, 0.5, 0), w4=(1.0, 0, 0))
    np.testing.assert_allclose(
        law("ablation-2")(P, view_of(ABL_POS, [far] * 2)), [6.0, 12.0, 0], atol=1e-5
    )


def test_ablations_attract_to_goal_when_visible():
    pc = one_percept(w1=(0.0, 5.0, 0), goal_visible=True)
    for name in ("ablation-1", "ablation-2", "ablation-3"):
        v = law(name)(P, view_of([[0.0, 0, 0], [0, 3.0, 0]], [pc] * 2))
        np.testing.assert_allclose(v, [6.0, 0, 0], atol=1e-5)


# --- McGuire --------------------------------------------------------------------------------


def test_hop_counts_chain():
    # 0 free; 1 → 0; 2 → 1; 3 → 2; 4 ↔ 5 isolated from any free agent.
    free = jnp.array([True, False, False, False, False, False])
    nbrs = jnp.array([[1], [0], [1], [2], [5], [4]], jnp.int32)
    h = controllers.hop_counts(free, nbrs)
    assert h.tolist()[:4] == [0, 1, 2, 3]
    assert h[4] == controllers.NO_CHAIN and h[5] == controllers.NO_CHAIN


def siphon_scene():
    """Agent 0 stuck at a wall (blind, at rest); 1 blind 2 m to -y; 2 free 3 m to +y; 3 blind
    2.5 m behind. Its 3 nearest are 1, 3, 2 (2, 2.5, 3 m): siphon toward the free one (2)."""
    pos = [[0.0, 0, 0], [0, -2.0, 0], [0, 3.0, 0], [-2.5, 0, 0]]
    flags = [False, False, True, False]
    return pos, [one_percept(goal_visible=f) for f in flags]


def test_siphon_points_to_nearest_free_neighbour():
    pos, pcs = siphon_scene()
    physics = make_physics(siphon_gain=4.0)
    view = view_of(pos, pcs, physics=physics)
    c = controllers.siphon_velocity(view, physics.siphon_gain, physics.siphon_stuck_speed)
    np.testing.assert_allclose(c, [0.0, 4.0, 0.0], atol=1e-6)
    # mcguire = baseline + C_siphon (before the clamp).
    np.testing.assert_allclose(
        law("mcguire")(P, view), np.asarray(law("baseline")(P, view)) + [0, 4.0, 0], atol=1e-5
    )


def test_siphon_follows_the_chain_when_no_free_neighbour():
    """Agent 0's only neighbour is 1 (k = 1), blind but next to free 2: siphon toward 1."""
    pos = [[0.0, 0, 0], [0, -2.0, 0], [0, -3.5, 0], [9.0, 9.0, 0]]
    pcs = [one_percept(goal_visible=f) for f in (False, False, True, False)]
    view = view_of(pos, pcs, k=1, cfg=Config())
    c = controllers.siphon_velocity(view, 3.0, 0.5)
    np.testing.assert_allclose(c, [0.0, -3.0, 0.0], atol=1e-6)


def test_no_siphon_when_free_moving_or_without_chain():
    pos, pcs = siphon_scene()
    # Moving toward g at 1 m/s (> 0.5 m/s): not stuck.
    vel = np.zeros((4, 3))
    vel[0] = [1.0, 0, 0]
    c = controllers.siphon_velocity(view_of(pos, pcs, vel=vel), 4.0, 0.5)
    np.testing.assert_array_equal(c, 0.0)
    # Sliding sideways (no progress toward g): still stuck, siphon on.
    vel[0] = [0.0, 1.5, 0]
    c = controllers.siphon_velocity(view_of(pos, pcs, vel=vel), 4.0, 0.5)
    np.testing.assert_allclose(c, [0.0, 4.0, 0.0], atol=1e-6)
    # The agent sees g: free, no siphon.
    free_pcs = [one_percept(goal_visible=True)] + pcs[1:]
    np.testing.assert_array_equal(controllers.siphon_velocity(view_of(pos, free_pcs), 4, 0.5), 0)
    # Nobody sees g: no chain, no siphon.
    blind = [one_percept()] * 4
    np.testing.assert_array_equal(controllers.siphon_velocity(view_of(pos, blind), 4.0, 0.5), 0)


# --- Olfati-Saber ---------------------------------------------------------------------------


def test_sigma_norm_and_gradient_closed_forms():
    z = jnp.array([3.0, 4.0, 0.0])  # |z| = 5
    eps = controllers.OS.eps
    expect = (math.sqrt(1 + eps * 25) - 1) / eps  # (√3.5 - 1)/0.1 = 8.7083
    assert float(controllers.sigma_norm(z)) == pytest.approx(expect, rel=1e-6)
    assert float(controllers.sigma_norm_of_distance(5.0)) == pytest.approx(expect, rel=1e-6)
    g = jax.grad(controllers.sigma_norm)(z)
    np.testing.assert_allclose(controllers.sigma_grad(z), g, rtol=1e-6)
    np.testing.assert_allclose(g, np.array([3.0, 4.0, 0]) / math.sqrt(3.5), rtol=1e-6)


def test_bump_function_values():
    h = 0.2
    b = lambda z: float(controllers.bump(jnp.float32(z), h))  # noqa: E731
    assert b(0.0) == 1.0 and b(0.1) == 1.0
    assert b(0.6) == pytest.approx(0.5, abs=1e-6)  # midway: ½(1 + cos(π/2))
    assert b(0.4) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.25)), rel=1e-6)
    assert b(1.0) == pytest.approx(0.0, abs=1e-7) and b(1.5) == 0.0 and b(-0.1) == 0.0


def test_action_functions():
    # a = b = 5: c = 0, φ(z) = 5 σ1(z); φ(0) = 0, odd.
    assert float(controllers.phi(0.0)) == pytest.approx(0.0, abs=1e-7)
    assert float(controllers.phi(1.0)) == pytest.approx(5 / math.sqrt(2), rel=1e-6)
    assert float(controllers.phi(3.0, a=1.0, b=4.0)) == pytest.approx(
        0.5 * (5 * (3.75 / math.sqrt(1 + 3.75**2)) - 3), rel=1e-6
    )  # c = 3/√16 = 0.75
    # φ_α vanishes at the lattice distance and beyond the range; repels inside.
    r_a, d_a = 5.0, 3.0
    assert float(controllers.phi_alpha(3.0, r_a, d_a)) == pytest.approx(0.0, abs=1e-6)
    assert float(controllers.phi_alpha(5.5, r_a, d_a)) == 0.0
    assert float(controllers.phi_alpha(1.0, r_a, d_a)) == pytest.approx(
        5 * (-2 / math.sqrt(5)), rel=1e-6
    )
    # φ_β: σ1(z - d) - 1 ≤ 0 inside the plateau, 0 beyond d_β.
    assert float(controllers.phi_beta(0.5, 1.5)) == pytest.approx(-1 / math.sqrt(2) - 1, rel=1e-6)
    assert float(controllers.phi_beta(1.6, 1.5)) == 0.0


def test_beta_agent_projection():
    q, w2 = jnp.array([0.0, 0, 0]), jnp.array([0.0, 1.0, 0])
    qb, pb = controllers.beta_agent(q, jnp.array([1.0, 2.0, 3.0]), w2)
    np.testing.assert_allclose(qb, w2)
    np.testing.assert_allclose(pb, [1.0, 0.0, 3.0], atol=1e-6)  # normal (ŷ) part removed


def test_olfati_saber_terms_by_hand():
    pm = make_params(phi_max=2.0)
    c1a, c2a, c1b, c2b, c1g, c2g = (float(x) for x in controllers.olfati_saber_gains(2.0))
    assert (c1a, c1b, c1g) == (4.0, 64.0, 16.0) and c2g == pytest.approx(8.0)
    # γ only: lone agent 10 m before g, at rest, no obstacle: u = c1γ · 10/√101 x̂.
    view = view_of([[0.0, 0, 0]], [one_percept()], k=0)
    u = controllers.olfati_saber_acceleration(pm, view)
    np.testing.assert_allclose(u, [16.0 * 10 / math.sqrt(101), 0, 0], rtol=1e-5)
    # Moving at 1 m/s toward g: the damping -c2γ p adds -8 x̂.
    view = view_of([[0.0, 0, 0]], [one_percept()], k=0, vel=[[1.0, 0, 0]])
    u = controllers.olfati_saber_acceleration(pm, view)
    np.testing.assert_allclose(u, [16.0 * 10 / math.sqrt(101) - 8.0, 0, 0], rtol=1e-5)
    # α pair at the lattice distance d = τ = 3 along ŷ, equal velocities: no α force.
    view = view_of([[0.0, 0, 0], [0, 3.0, 0]], [one_percept()] * 2, goal=jnp.zeros(3))
    np.testing.assert_allclose(controllers.olfati_saber_acceleration(pm, view), 0, atol=1e-5)
    # α pair at 1 m: repulsion c1α φ_α(z) σ_ε(q_j - q_i) along ŷ.
    view = view_of([[0.0, 0, 0], [0, 1.0, 0]], [one_percept()] * 2, goal=jnp.zeros(3))
    eps = controllers.OS.eps
    sn = lambda d: (math.sqrt(1 + eps * d * d) - 1) / eps  # noqa: E731
    z, r_a, d_a = sn(1.0), sn(3.6), sn(3.0)
    expect = 4.0 * 5 * (z - d_a) / math.sqrt(1 + (z - d_a) ** 2) * (1 / math.sqrt(1 + eps))
    assert 0 < z / r_a < 0.2  # on the bump's plateau
    np.testing.assert_allclose(
        controllers.olfati_saber_acceleration(pm, view), [0, expect, 0], rtol=1e-5, atol=1e-6
    )
    # β: obstacle point 0.5 m to +y, agent at rest at g (no γ): c1β φ_β(z) σ_ε(w2 - q).
    pc = one_percept(w2=(0.0, 0.5, 0))
    view = view_of([[0.0, 0, 0]], [pc], k=0, goal=jnp.zeros(3))
    zb, db = sn(0.5), sn(1.8)
    expect = 64.0 * ((zb - db) / math.sqrt(1 + (zb - db) ** 2) - 1) * 0.5 / math.sqrt(1.025)
    np.testing.assert_allclose(
        controllers.olfati_saber_acceleration(pm, view), [0, expect, 0], rtol=1e-5, atol=1e-6
    )
    assert expect < 0  # pushes away from the obstacle


def test_olfati_saber_velocity_command_and_clamp():
    view = view_of([[0.0, 0, 0]], [one_percept()], k=0, physics=make_physics(vel_time_constant=0.1))
    pm = make_params(phi_max=2.0)
    u = controllers.olfati_saber_acceleration(pm, view)
    v = law("olfati-saber")(pm, view)
    np.testing.assert_allclose(v, 0.1 * np.asarray(u), rtol=1e-5)  # |0.1 u| ≈ 1.59 < 2
    v_slow = law("olfati-saber")(pm, dataclasses.replace(view, physics=make_physics()))
    assert float(jnp.linalg.norm(v_slow)) == pytest.approx(2.0, rel=1e-5)  # 0.3 u clamped


@pytest.mark.parametrize("name", sorted(set(CONTROLLERS)))
def test_every_law_bounded_finite_and_jittable(name):
    rng = np.random.default_rng(3)
    pos = jnp.asarray(rng.normal(size=(4, 3)) * 2, jnp.float32)
    vel = jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)
    pcs = stack(
        [one_percept(w2=(1.0, 1.0, 0), w3=(2.0, 0.3, 0), goal_visible=i % 2 == 0) for i in range(4)]
    )
    pm = make_params()
    f = jax.jit(lambda p: registry.flock_velocities(pm, name, 3, p, vel, pcs, GOAL, cfg=Config()))
    v = np.asarray(f(pos))
    assert v.shape == (4, 3) and np.all(np.isfinite(v))
    assert np.all(np.linalg.norm(v, axis=1) <= 2.0 * (1 + 1e-5))


# --- Readings of eq. 5 in every controller that uses it ------------------------------------


def test_eq5_readings_in_baseline_and_ablations():
    """Wall at +y: w2 1 m away. Neighbour 5 m to -y pulls away from the wall: 6·(3-5)·ŷ =
    -12ŷ (v·n̂ > 0 with n̂ = p̂(i-w2) = -ŷ). Goal 6x̂, w2 term 12·(0.5/1.5)·(-ŷ) = -4ŷ.
    Baseline "both": the pull is removed → (6, -4, 0); "obstacle-ward": kept → (6, -16, 0)."""
    pos = [[0.0, 0, 0], [0, -5.0, 0]]
    pc = one_percept(w2=(0.0, 1.0, 0))
    for sides, want in (("both", [6, -4, 0]), ("obstacle-ward", [6, -16, 0])):
        cfg = make_config(eq5_sides=sides)
        for name in ("baseline", "mcguire"):
            # goal visible for every agent: no siphon, so mcguire = baseline
            view = view_of(pos, [one_percept(w2=(0.0, 1.0, 0), goal_visible=True)] * 2, cfg=cfg)
            np.testing.assert_allclose(law(name)(P, view), want, rtol=1e-5, atol=1e-5)
        # ablation-2: same w2 projection, attraction to w1 (5 m along +x → 6x̂)
        view = view_of(pos, [pc] * 2, cfg=cfg)
        np.testing.assert_allclose(law("ablation-2")(P, view), want, rtol=1e-5, atol=1e-5)


def test_eq5_gate_in_ablation3():
    """w2 2 m away (beyond σs), w3 1 m from w4 along +y: mode 3's eq. 5 is on only with the
    "either" gate. Neighbour 1 m to -y pushes 12ŷ; w1 5 m along +x → 6x̂; mode 3's eq. 4 has
    only the w3/w4 term, 12·(0.5/1.5)·(-ŷ) = -4ŷ. obstacle: (6, 8, 0); either: (6, -4, 0)."""
    pos = [[0.0, 0, 0], [0, -1.0, 0]]
    pc = one_percept(w2=(0.0, 2.0, 0), w3=(1.0, 1.0, 0), w4=(1.0, 0, 0))
    for gate, want in (("obstacle", [6, 8, 0]), ("either", [6, -4, 0])):
        view = view_of(pos, [pc] * 2, cfg=make_config(eq5_gate=gate))
        np.testing.assert_allclose(law("ablation-3")(P, view), want, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(law("goflock")(P, view), want, rtol=1e-5, atol=1e-5)


def test_eq1_axis_scaling_in_controllers():
    """Baseline by hand (-6, 18, 0) far from obstacles (see above), clipped per axis at φmax
    = 2: (-2, 2, 0); the norm clamp gives (-6, 18, 0)·2/√360."""
    pos = [[0.0, 0, 0], [0, -1.0, 0], [0, 4.0, 0], [-5.0, 0, 0]]
    p2 = make_params(phi_max=2.0)
    for scaling, want in (("axis", [-2, 2, 0]), ("norm", np.array([-6, 18, 0]) / 360**0.5 * 2)):
        cfg = make_config(eq1_scaling=scaling)
        view = view_of(pos, [one_percept()] * 4, cfg=cfg)
        np.testing.assert_allclose(law("baseline")(p2, view), want, rtol=1e-5, atol=1e-6)


def test_rollout_default_is_the_texts_eq5_and_other_readings_differ():
    """A flight at a wall: the default Config flies exactly as ``eq5_gate=obstacle``, while
    ``eq5_gate=either`` and ``eq5_sides=obstacle-ward`` run (finite) and fly differently."""
    from goflock_jax import sim
    from goflock_jax import world as world_lib

    world = world_lib.make_world(
        boxes=[{"center": [9.0, 0.3, 0.0], "size": [1.0, 6.0, 100.0], "yaw": 0.1}],
        bounds=[[0.0, -8.0, 0.0], [24.0, 8.0, 6.0]],
        starts=[[3.0, -1.5, 3.0], [3.0, 1.5, 3.0], [5.0, 0.0, 3.0]],
        goal=[21.0, 0.0, 3.0], capacity=(1, 1, 1),
    )  # fmt: skip
    base = make_config(grid_shape=(24, 16, 6), grid_cell=1.0, t_max=5.0,
                               n_neighbours=2, path_steps=24)  # fmt: skip
    key = jax.random.PRNGKey(0)

    def fly(**reading):
        cfg = with_settings(base, **reading)
        return np.asarray(
            jax.jit(sim.rollout, static_argnums=1)(make_params(), cfg, world, key).pos
        )

    default = fly()
    np.testing.assert_array_equal(default, fly(eq5_gate="obstacle", eq5_sides="both"))
    for reading in (dict(eq5_gate="either"), dict(eq5_sides="obstacle-ward")):
        other = fly(**reading)
        assert np.all(np.isfinite(other))
        assert np.abs(other - default).max() > 1e-3, reading
