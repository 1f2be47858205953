"""APF terms (paper eqs. 1-5) against values derived by hand, plus invariants as properties."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from goflock_jax import apf, numerics, registry
from goflock_jax.params import make_config, make_params
from goflock_jax.types import Percept

P = make_params()  # φn=6, φg=6, φo=12, τ=3, σs=1.5, β=0.3, φmax=2
FAR = jnp.array([1e4, 1e4, 1e4])


def percept(w1=(10.0, 0, 0), w2=FAR, w3=FAR, w4=(0.0, 0, 0), goal_visible=False):
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return Percept(f(w1), f(w2), f(w3), f(w4), jnp.array(goal_visible))


def test_neighbour_term_hand_values():
    zero = jnp.zeros(3)
    # |p| = 1: τ - 1 = 2 > β, push away from j along p̂_{i-j} = -x: 6 · 2 = 12 m/s.
    np.testing.assert_allclose(apf.neighbour_term(P, zero, jnp.array([1.0, 0, 0])), [-12, 0, 0])
    # |p| = 5: τ - 5 = -2, pull toward j (+y): 6 · (-2) · (-ŷ) = +12 ŷ.
    np.testing.assert_allclose(apf.neighbour_term(P, zero, jnp.array([0, 5.0, 0])), [0, 12, 0])
    # |p| = 2.8 and 3.25: |τ - |p|| ≤ β = 0.3, dead band → 0.
    for d in (2.8, 3.25):
        np.testing.assert_array_equal(apf.neighbour_term(P, zero, jnp.array([0, 0, d])), 0.0)
    # Just outside the band: |p| = 3.4, error -0.4 → 6 · (-0.4) · (-ẑ) = 2.4 ẑ.
    np.testing.assert_allclose(
        apf.neighbour_term(P, zero, jnp.array([0, 0, 3.4])), [0, 0, 2.4], rtol=1e-5
    )


def test_goal_term_hand_values():
    zero = jnp.zeros(3)
    # Close target: φg |p| = 6 · 0.5 = 3 m/s (below the cap φg = 6).
    np.testing.assert_allclose(apf.goal_term(P, zero, jnp.array([0.3, 0.4, 0])), [1.8, 2.4, 0])
    # Far target: capped at φg = 6 m/s.
    np.testing.assert_allclose(apf.goal_term(P, zero, jnp.array([0, 0, -20.0])), [0, 0, -6])


def test_obstacle_term_hand_values():
    zero = jnp.zeros(3)
    # w2 at 1 m along +x: 12 · (1.5 - 1)/1.5 = 4 m/s along p̂_{i-w2} = -x.
    pc = percept(w2=(1.0, 0, 0))
    np.testing.assert_allclose(apf.obstacle_term(P, zero, pc), [-4, 0, 0], rtol=1e-6)
    # w3 0.5 m from w4 along +y: 12 · (1.0 / 1.5) = 8 m/s along p̂_{w4-w3} = -y.
    pc = percept(w3=(2.0, 0.5, 0), w4=(2.0, 0, 0))
    np.testing.assert_allclose(apf.obstacle_term(P, zero, pc), [0, -8, 0], rtol=1e-6)
    # Beyond σs nothing pushes.
    pc = percept(w2=(0, 0, 1.6), w3=(3.0, 1.7, 0), w4=(3.0, 0, 0))
    np.testing.assert_array_equal(apf.obstacle_term(P, zero, pc), 0.0)


def test_goflock_velocity_composite_hand_value():
    """Goal at 10 m (+x, visible), one neighbour 1 m to -y, wall 1 m to +y via w2 and w3/w4."""
    p = make_params(phi_max=100.0)  # no clamping, to check the sum itself
    zero = jnp.zeros(3)
    pc = percept(w1=(5.0, 0, 0), w2=(0, 1.0, 0), w3=(1.0, 1.0, 0), w4=(1.0, 0, 0),
                 goal_visible=True)  # fmt: skip
    nbr = jnp.array([[0.0, -1.0, 0]])
    v = apf.goflock_velocity(p, zero, nbr, pc, jnp.array([10.0, 0, 0]))
    # goal: (6,0,0); neighbour (0,12,0) loses its y component (eq. 5, n̂ = -y) → 0;
    # obstacle: w2 term 12·(0.5/1.5)·(-y) = -4y, w3/w4 term the same → (0,-8,0).
    np.testing.assert_allclose(v, [6, -8, 0], rtol=1e-5, atol=1e-5)


def test_projection_gate_off_far_from_obstacles():
    p = make_params(phi_max=100.0)
    pc = percept(w1=(5.0, 0, 0), w2=(0, 5.0, 0), w3=(1.0, 5.0, 0), w4=(1.0, 0, 0))
    v = apf.goflock_velocity(p, jnp.zeros(3), jnp.array([[0.0, -1.0, 0]]), pc, FAR)
    # Target w1 5 m away: φg-capped 6 m/s along +x; neighbour keeps its full 12 m/s along +y.
    np.testing.assert_allclose(v, [6, 12, 0], rtol=1e-5)


def test_clamp_speed():
    v = apf.clamp_speed(jnp.array([3.0, 4.0, 0.0]), jnp.float32(2.0))
    np.testing.assert_allclose(v, [1.2, 1.6, 0.0], rtol=1e-6)
    slow = jnp.array([0.3, 0.4, 0.0])
    np.testing.assert_allclose(apf.clamp_speed(slow, jnp.float32(2.0)), slow)


vec = st.lists(st.floats(-8, 8, allow_nan=False, width=32), min_size=3, max_size=3)


@settings(max_examples=60, deadline=None)
@given(p_i=vec, nbrs=st.lists(vec, min_size=3, max_size=3), w2=vec, w3=vec, w4=vec, w1=vec)
def test_properties_projection_and_speed(p_i, nbrs, w2, w3, w4, w1):
    pc = percept(w1=w1, w2=w2, w3=w3, w4=w4)
    p_i, nbrs = jnp.asarray(p_i, jnp.float32), jnp.asarray(nbrs, jnp.float32)
    v = apf.neighbour_term(P, p_i, nbrs)
    n = numerics.safe_unit(pc.w4 - pc.w3)
    tilde = apf.project_out(v, pc.w4 - pc.w3)
    # After eq. 5 no neighbour component points along p̂(w3 - w4).
    assert np.all(np.abs(np.asarray(tilde @ n)) <= 1e-4 * (1 + np.abs(np.asarray(v)).max()))
    out = apf.goflock_velocity(P, p_i, nbrs, pc, jnp.asarray(w1, jnp.float32))
    assert np.all(np.isfinite(np.asarray(out)))
    assert float(jnp.linalg.norm(out)) <= float(P.phi_max) * (1 + 1e-5)


def test_zero_safe_when_points_coincide():
    """Two agents at one point and an agent on w2/w3/w4: finite values and gradients."""
    pc = percept(w1=(0.0, 0, 0), w2=(0.0, 0, 0), w3=(0.0, 0, 0), w4=(0.0, 0, 0))

    def loss(params, p):
        v = apf.goflock_velocity(params, p, jnp.stack([p, p, p + 1.0]), pc, p)
        return jnp.sum(v**2)

    p0 = jnp.zeros(3)
    value, (g_params, g_pos) = jax.value_and_grad(loss, argnums=(0, 1))(P, p0)
    assert np.isfinite(float(value))
    for leaf in jax.tree_util.tree_leaves(g_params) + [g_pos]:
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_nearest_neighbours_matches_numpy():
    rng = np.random.default_rng(1)
    pos = rng.normal(size=(7, 3)).astype(np.float32) * 3
    for i in range(7):
        got = set(np.asarray(apf.nearest_neighbours(jnp.asarray(pos), i, 3)).tolist())
        d = np.linalg.norm(pos - pos[i], axis=1)
        d[i] = np.inf
        assert got == set(np.argsort(d)[:3].tolist())


def test_neighbours_nearest_first_ties_to_lower_index_like_a_stable_sort():
    """apf.k_smallest (argmin rounds) orders as NumPy's stable argsort: the order matters, the
    law sums the neighbour terms in it. Integer grid positions make many exact ties."""
    rng = np.random.default_rng(4)
    for m, k in [(9, 3), (6, 5), (4, 0)]:
        pos = rng.integers(-2, 3, size=(m, 3)).astype(np.float32)
        table = np.asarray(jax.jit(apf.flock_neighbours, static_argnums=1)(pos, k))
        one = jax.jit(jax.vmap(apf.nearest_neighbours, (None, 0, None)), static_argnums=2)
        rows = one(pos, jnp.arange(m), k)
        assert table.shape == (m, k) and table.dtype == np.int32
        np.testing.assert_array_equal(np.asarray(rows), table)
        for i in range(m):
            d2 = np.sum((pos - pos[i]) ** 2, axis=1)
            d2[i] = np.inf
            np.testing.assert_array_equal(table[i], np.argsort(d2, kind="stable")[:k])


@pytest.mark.parametrize("m", [1, 3])
def test_flock_velocities_shapes_and_bound(m):
    rng = np.random.default_rng(m)
    pos = jnp.asarray(rng.normal(size=(m, 3)) * 2, jnp.float32)
    pcs = jax.vmap(lambda _: percept())(jnp.arange(m))
    goal = jnp.array([20.0, 0, 0])
    v = registry.flock_velocities(P, "goflock", min(m - 1, 3), pos, pos * 0, pcs, goal)
    assert v.shape == (m, 3)
    assert np.all(np.linalg.norm(np.asarray(v), axis=1) <= 2.0 + 1e-5)


@pytest.mark.parametrize("seed", [0, 1])
def test_smooth_surrogates_tend_to_the_exact_form(seed):
    """With temperature T → 0 the smoothed law converges to eqs. 1-5 as written."""
    rng = np.random.default_rng(seed)
    pos = jnp.asarray(rng.normal(size=(6, 3)) * 2.5, jnp.float32)
    pc = percept(w1=(6.0, 1.0, 0), w2=tuple(rng.normal(size=3)), w3=(2.0, 0.8, 0),
                 w4=(2.0, 0.0, 0))  # fmt: skip
    goal = jnp.array([9.0, 0, 0])
    exact = apf.goflock_velocity(P, pos[0], pos[apf.nearest_neighbours(pos, 0, 3)], pc, goal)
    errors = []
    for t in (0.3, 0.03, 0.003, 0.0003):
        w = apf.soft_neighbour_weights(pos, 0, 3, t)
        smooth = apf.goflock_velocity(P, pos[0], pos, pc, goal, w, t)
        errors.append(float(jnp.linalg.norm(smooth - exact)))
    assert errors[-1] < 1e-3 * (1 + float(jnp.linalg.norm(exact))), errors
    assert errors[-1] <= errors[0]


def test_soft_primitives_limits():
    x = jnp.linspace(-2, 2, 9)
    np.testing.assert_allclose(apf.soft_relu(x, 1e-4), np.maximum(x, 0), atol=1e-4)
    np.testing.assert_allclose(apf.soft_step(x + 0.25, 1e-4), (x + 0.25 > 0), atol=1e-6)
    np.testing.assert_allclose(apf.soft_min(x, 0.5, 1e-4), np.minimum(x, 0.5), atol=1e-4)
    # Smooth versions have finite, non-zero gradients where the hard ones are flat.
    g = jax.grad(lambda b: apf.soft_step(b - 1.0, 0.5))(jnp.float32(0.0))
    assert np.isfinite(float(g)) and float(g) > 0


# --- Readings of eqs. 1 and 5 (Config.readings: eq5_gate, eq5_sides, eq1_scaling) ---------------

NO_CLAMP = make_params(phi_max=100.0)


def _cfg(**kw):

    return make_config(**kw)


def test_eq5_gate_hand_values():
    """w2 2 m away (beyond σs = 1.5), w3 1 m from w4: only the "either" gate switches eq. 5 on.

    Neighbour 1 m to -y: v_ij = 6·(3-1)·ŷ = 12ŷ. Goal: w1 5 m along +x → 6x̂. Eq. 4: w3/w4
    term 12·(0.5/1.5)·p̂(w4-w3) = -4ŷ, w2 term 0. "obstacle": ṽ = v → (6, 8, 0); "either":
    n̂ = -ŷ, ṽ = 12ŷ - (-12)(-ŷ) = 0 → (6, -4, 0).
    """
    pc = percept(w1=(5.0, 0, 0), w2=(0, 2.0, 0), w3=(1.0, 1.0, 0), w4=(1.0, 0, 0))
    nbr = jnp.array([[0.0, -1.0, 0]])
    zero = jnp.zeros(3)
    text = apf.goflock_velocity(NO_CLAMP, zero, nbr, pc, FAR, cfg=_cfg(eq5_gate="obstacle"))
    either = apf.goflock_velocity(NO_CLAMP, zero, nbr, pc, FAR, cfg=_cfg(eq5_gate="either"))
    np.testing.assert_allclose(text, [6, 8, 0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(either, [6, -4, 0], rtol=1e-5, atol=1e-5)
    # The default is the text's gate.
    np.testing.assert_array_equal(apf.goflock_velocity(NO_CLAMP, zero, nbr, pc, FAR), text)
    np.testing.assert_allclose(apf.eq5_gate_distance(zero, pc, "obstacle"), 2.0)
    np.testing.assert_allclose(apf.eq5_gate_distance(zero, pc, "either"), 1.0)


def test_eq5_sides_hand_values():
    """n̂ = p̂(w4-w3) = -ŷ points away from an obstacle at +y. A push toward it (v·n̂ < 0) is
    removed by both readings; a pull away from it (v·n̂ > 0) only by "both"."""
    away = jnp.array([0.0, -1.0, 0.0])
    toward_obstacle = jnp.array([[6.0, 6.0, 0.0]])  # v·n̂ = -6
    away_from_it = jnp.array([[6.0, -6.0, 0.0]])  # v·n̂ = +6
    for v in (toward_obstacle, away_from_it):
        np.testing.assert_allclose(apf.project_out(v, away, "both"), [[6, 0, 0]], atol=1e-6)
    np.testing.assert_allclose(
        apf.project_out(toward_obstacle, away, "obstacle-ward"), [[6, 0, 0]], atol=1e-6
    )
    np.testing.assert_array_equal(
        apf.project_out(away_from_it, away, "obstacle-ward"), away_from_it
    )
    # Composite: wall at +y 1 m away (w2, gate on), w3 1 m from w4. Neighbour A 1 m to -y
    # pushes 12ŷ (toward the wall), neighbour B 5 m to -y pulls 6·(3-5)·ŷ = -12ŷ (away).
    # Eq. 4: w2 term -4ŷ, w3/w4 term -4ŷ; goal 6x̂. "both": ṽ_A = ṽ_B = 0 → (6, -8, 0);
    # "obstacle-ward": ṽ_A = 0, ṽ_B = -12ŷ → (6, -20, 0).
    pc = percept(w1=(5.0, 0, 0), w2=(0, 1.0, 0), w3=(1.0, 1.0, 0), w4=(1.0, 0, 0))
    nbrs = jnp.array([[0.0, -1.0, 0], [0.0, -5.0, 0]])
    zero = jnp.zeros(3)
    both = apf.goflock_velocity(NO_CLAMP, zero, nbrs, pc, FAR, cfg=_cfg(eq5_sides="both"))
    ward = apf.goflock_velocity(NO_CLAMP, zero, nbrs, pc, FAR, cfg=_cfg(eq5_sides="obstacle-ward"))
    np.testing.assert_allclose(both, [6, -8, 0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ward, [6, -20, 0], rtol=1e-5, atol=1e-5)


def test_eq1_scaling_hand_values():
    v = jnp.array([3.0, -4.0, 0.5])
    np.testing.assert_allclose(apf.scale_command(v, 2.0, "axis"), [2.0, -2.0, 0.5])
    np.testing.assert_allclose(
        apf.scale_command(v, 2.0, "norm"), np.array([3.0, -4.0, 0.5]) * 2 / np.sqrt(25.25),
        rtol=1e-6,
    )  # fmt: skip
    # The composite law applies it: (6, 8, 0) of the gate test above, clipped per axis at 2.
    pc = percept(w1=(5.0, 0, 0), w2=(0, 2.0, 0), w3=(1.0, 1.0, 0), w4=(1.0, 0, 0))
    out = apf.goflock_velocity(
        P, jnp.zeros(3), jnp.array([[0.0, -1.0, 0]]), pc, FAR, cfg=_cfg(eq1_scaling="axis")
    )
    np.testing.assert_allclose(out, [2, 2, 0], rtol=1e-5, atol=1e-5)


def test_readings_bad_names_raise():
    with pytest.raises(ValueError, match="eq5_gate"):
        apf.eq5_gate_distance(jnp.zeros(3), percept(), "nearest")
    with pytest.raises(ValueError, match="eq5_sides"):
        apf.project_out(jnp.ones((1, 3)), jnp.ones(3), "left")
    with pytest.raises(ValueError, match="eq1_scaling"):
        apf.scale_command(jnp.ones(3), 2.0, "minmax")
    from goflock_jax.params import Config, validate_config

    for field in ("eq5_gate", "eq5_sides", "eq1_scaling", "start_formation", "pillars_layout"):
        with pytest.raises(ValueError, match=f"Config.readings.{field}"):
            validate_config(_cfg(**{field: "bogus"}))
    validate_config(Config())


@pytest.mark.parametrize(
    "reading",
    [dict(eq5_gate="either"), dict(eq5_sides="obstacle-ward"), dict(eq1_scaling="axis")],
)
def test_smooth_surrogates_tend_to_each_reading(reading):
    """The T > 0 forms of every reading converge to its exact form."""
    rng = np.random.default_rng(3)
    pos = jnp.asarray(rng.normal(size=(6, 3)) * 2.5, jnp.float32)
    pc = percept(w1=(6.0, 1.0, 0), w2=(0.3, 1.1, 0.2), w3=(2.0, 0.8, 0), w4=(2.0, 0.0, 0))
    goal = jnp.array([9.0, 0, 0])
    cfg = _cfg(**reading)
    exact = apf.goflock_velocity(
        P, pos[0], pos[apf.nearest_neighbours(pos, 0, 3)], pc, goal, cfg=cfg
    )
    errors = []
    for t in (0.3, 0.003, 0.0003):
        w = apf.soft_neighbour_weights(pos, 0, 3, t)
        errors.append(
            float(jnp.linalg.norm(apf.goflock_velocity(P, pos[0], pos, pc, goal, w, t, cfg=cfg)
                                  - exact))
        )  # fmt: skip
    assert errors[-1] < 1e-3 * (1 + float(jnp.linalg.norm(exact))), errors
