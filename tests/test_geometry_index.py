"""The candidate index of a world's primitives (geometry.geometry_index) and the known-map
speed-ups: the index holds the nearest primitive of every point (NumPy float64 reference), the
indexed distances and rasterisation equal the exhaustive ones, the known-map pipeline with the
index and the fitted capacity equals the exhaustive one bit for bit, the component-wise box and
cylinder formulas stay within 2 ulps of the vector ones and of float64 NumPy, and
scenario_loop "auto" picks vmap on accelerators."""

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goflock_jax import geometry, metrics, perception, scenarios, sim, world
from goflock_jax.params import make_config, make_params, with_settings
from goflock_jax.physics import default_physics

SCENES = [("pillars", 3), ("wall", 5), ("forest", 1)]


@pytest.fixture(scope="module", params=SCENES, ids=[s for s, _ in SCENES])
def world_and_index(request):
    name, seed = request.param
    world = scenarios.SCENARIOS[name](seed)
    shape = geometry.index_shape(scenarios.SCENARIO_GRID[name], 0.5)
    build = jax.jit(lambda w: geometry.geometry_index(w, geometry.known_grid_origin(w), shape))
    return name, world, build(world)


def _points(world, n, seed, margin=0.0):
    lo, hi = (np.asarray(b, np.float64) for b in world.bounds)
    return np.random.default_rng(seed).uniform(lo - margin, hi + margin, (n, 3)).astype(np.float32)


def test_every_cell_holds_the_nearest_primitive_float64(world_and_index):
    """At random points the primitive nearest in float64 (NumPy, independent of the JAX code) is
    among the candidates of the point's cell, and every cell of these worlds is exact."""
    _, world, index = world_and_index
    assert bool(jnp.all(index.exact))
    pts = _points(world, 3000, 0)
    per = geometry.np_primitive_distances(world, pts)
    kinds = [("box", "box_mask", "box", "box_ok"), ("cylinder", "cyl_mask", "cyl", "cyl_ok"),
             ("ellipsoid", "ell_mask", "ell", "ell_ok")]  # fmt: skip
    best = np.full(len(pts), np.inf)
    best_kind = np.zeros(len(pts), int)
    best_idx = np.zeros(len(pts), int)
    for k, (kind, mask, _, _) in enumerate(kinds):
        d = per[kind]
        if d.shape[1]:
            valid = np.flatnonzero(np.asarray(getattr(world, mask)))
            j = np.argmin(d, 1)
            closer = d[np.arange(len(pts)), j] < best
            best = np.where(closer, d[np.arange(len(pts)), j], best)
            best_kind = np.where(closer, k, best_kind)
            best_idx = np.where(closer, valid[j], best_idx)
    cells = np.floor((pts - np.asarray(index.origin)) / geometry.INDEX_CELL).astype(int)
    inside = np.all((cells >= 0) & (cells < np.asarray(index.exact.shape)), 1)
    assert inside.mean() > 0.95
    for p in np.flatnonzero(inside):
        _, _, slots, ok = kinds[best_kind[p]]
        at = tuple(cells[p])
        cand = np.asarray(getattr(index, slots)[at])[np.asarray(getattr(index, ok)[at])]
        assert best_idx[p] in cand, (pts[p], best_kind[p], best_idx[p], cand)


def test_indexed_distance_equals_exhaustive_inside_outside_and_on_fallback(world_and_index):
    """Points inside the index, outside it (the exhaustive fallback) and an index whose cells are
    all marked inexact (fallback everywhere): the same signed distances as `signed_distance`."""
    _, world, index = world_and_index
    pts = jnp.asarray(_points(world, 2000, 1, margin=3.0))
    want = jax.jit(jax.vmap(lambda p: geometry.signed_distance(world, p)))(pts)
    indexed = jax.jit(jax.vmap(geometry.signed_distance_indexed, (None, None, 0)))
    no_cell = dataclasses.replace(index, exact=jnp.zeros_like(index.exact))
    for idx in (index, no_cell):
        got = indexed(world, idx, pts)
        # the same formula on the same primitive; XLA may round a fused multiply-add of it
        # differently in another compiled program (up to ~10 % of these points by 1-2 ulp):
        # allow 2 float32 ulps of the coordinates (< 64 m)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=2 * 2**-18)


def test_indexed_rasterisation_equals_exhaustive(world_and_index):
    name, world, index = world_and_index
    shape = scenarios.SCENARIO_GRID[name]
    origin = geometry.known_grid_origin(world)
    for inflate in (0.3 + 0.5 * 3**0.5 / 2, 1.0):
        want = jax.jit(lambda w, i=inflate: geometry.rasterize(w, origin, 0.5, shape, i))(world)
        got = jax.jit(lambda w, x, i=inflate: geometry.rasterize(w, origin, 0.5, shape, i, x))(
            world, index
        )
        assert bool(jnp.array_equal(got, want)) and 0 < int(want.sum()) < want.size
    # every index cell inexact: the rasterisation falls back to all primitives
    no_cell = dataclasses.replace(index, exact=jnp.zeros_like(index.exact))
    got = jax.jit(lambda w, x: geometry.rasterize(w, origin, 0.5, shape, 1.0, x))(world, no_cell)
    assert bool(jnp.array_equal(got, want))


@pytest.mark.parametrize("name,n", [("pillars", 16), ("wall", 8)])
def test_known_pipeline_with_index_equals_exhaustive_bitwise(monkeypatch, name, n):
    """A batch of known-map rollouts rasterised through the candidate index (the scenario's
    full capacity) equals the exhaustive path over the capacity fitted to the batch
    (`world.fit_capacity`, unused kinds dropped) bit for bit."""
    cfg = make_config(grid_shape=scenarios.SCENARIO_GRID[name], t_max=4.0)
    params = make_params()
    worlds = scenarios.scenario_batch(name, range(40, 40 + n))
    keys = jax.random.split(jax.random.key(3), n)
    runs = {}
    fitted = world.fit_capacity(worlds, drop_unused=True)
    assert name == "wall" or fitted.capacity < worlds.capacity
    assert name != "pillars" or fitted.capacity[2] == 0  # no ellipsoid slot left
    # the full pillar capacity rasterises through the index, the fitted one needs none
    assert geometry.index_pays(worlds.capacity) == (name == "pillars")
    for indexed in (True, False):
        monkeypatch.setattr(perception, "INDEXED_GEOMETRY", indexed)
        runs[indexed] = jax.jit(
            lambda w, k: jax.vmap(lambda w1, k1: sim.rollout(params, cfg, w1, k1))(w, k)
        )(worlds if indexed else fitted, keys)
    assert runs[True].pos.shape == (n, cfg.n_ticks, 9, 3)
    for field in ("pos", "vel", "active", "min_interagent", "min_obstacle", "w1"):
        a, b = np.asarray(getattr(runs[True], field)), np.asarray(getattr(runs[False], field))
        assert a.tobytes() == b.tobytes(), field
    assert bool(jnp.any(jnp.abs(runs[True].pos[:, -1] - worlds.starts) > 1.0))


@pytest.mark.parametrize("backend", ["gpu", "tpu", "cpu"])
def test_scenario_loop_auto_is_vmap_on_accelerators(monkeypatch, backend):
    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    depth, known = make_config(perception="depth"), make_config(perception="known")
    assert sim.scenario_loop(known) == ("groups" if backend == "cpu" else "vmap")
    assert sim.scenario_loop(depth) == ("map" if backend == "cpu" else "vmap")
    for loop in ("map", "vmap"):
        assert sim.scenario_loop(with_settings(depth, scenario_loop=loop)) == loop


def test_fit_capacity_keeps_every_valid_slot():
    """Trailing slots masked in every world go (rounded up to the multiple, at least 1); a
    valid slot after a padding slot keeps everything before it; a traced world is untouched."""
    worlds = scenarios.scenario_batch("pillars", range(6))
    fitted = world.fit_capacity(worlds)
    for kind, cap in zip(("box", "cyl", "ell"), fitted.capacity, strict=True):
        mask = np.asarray(getattr(worlds, f"{kind}_mask"))
        last = max(np.flatnonzero(mask.any(0)), default=-1) + 1
        assert cap == max(1, -(-last // world.CAPACITY_MULTIPLE) * world.CAPACITY_MULTIPLE)
        assert int(mask.sum()) == int(np.asarray(getattr(fitted, f"{kind}_mask")).sum())
        for f in ("center", "mask"):
            a, b = (
                np.asarray(getattr(worlds, f"{kind}_{f}")),
                np.asarray(getattr(fitted, f"{kind}_{f}")),
            )
            np.testing.assert_array_equal(a[:, :cap], b)
    one = world.world_at(worlds, 0)
    gap = dataclasses.replace(one, cyl_mask=one.cyl_mask.at[0].set(False).at[40].set(True))
    assert world.fit_capacity(gap, multiple=1).capacity[1] == 41
    assert world.fit_capacity(one, multiple=1000).capacity == one.capacity
    traced = jax.eval_shape(lambda w: world.fit_capacity(w).box_mask, worlds)
    assert traced.shape == worlds.box_mask.shape


@pytest.fixture(scope="module")
def flat_and_stacked(world_and_index):
    """Signed distances and nearest points at random points (some inside obstacles) by the
    component-wise formulas (the default) and by the vector ones (the reference)."""
    name, w, _ = world_and_index
    pts = jnp.asarray(_points(w, 4000, 2, margin=2.0))
    out = {}
    for flat in (True, False):
        geometry.FLAT_PRIMITIVES = flat
        try:
            out[flat] = jax.jit(jax.vmap(lambda p: geometry.nearest_obstacle_point(w, p)))(pts)
        finally:
            geometry.FLAT_PRIMITIVES = True
    return w, np.asarray(pts), out


def test_flat_primitives_within_2ulp_of_reference_and_float64(flat_and_stacked):
    """XLA fuses a multiply-add of the component-wise norms that the vector form rounds
    separately: distances and nearest points within 2 float32 ulps of the reference formulas
    (coordinates < 64 m: ulp <= 2^-18 m), both within float32 round-off of float64 NumPy."""
    w, pts, out = flat_and_stacked
    (pt_flat, sd_flat), (pt_ref, sd_ref) = out[True], out[False]
    ulp2 = 2 * 2.0**-18
    np.testing.assert_allclose(np.asarray(sd_flat), np.asarray(sd_ref), rtol=0, atol=ulp2)
    np.testing.assert_allclose(np.asarray(pt_flat), np.asarray(pt_ref), rtol=0, atol=ulp2)
    want = geometry.np_signed_distance(w, pts)
    for sd in (sd_flat, sd_ref):
        np.testing.assert_allclose(np.asarray(sd, np.float64), want, rtol=0, atol=2e-5)
    assert np.any(want < 0) and np.any(want > 1.0)


@pytest.mark.slow
@pytest.mark.parametrize("name,t_max", [("pillars", 40.0), ("wall", 30.0)])
def test_flat_primitives_keep_flight_outcomes(monkeypatch, name, t_max):
    """16 flights to the goal with the component-wise formulas and with the reference ones:
    the 1-2 ulp differences of the distances are amplified by the flock's interactions (final
    positions differ by up to ~3 m in the pillar field, ~2e-5 m at the wall), yet every flight's
    outcome is the same and its metrics agree within the stated tolerances."""
    cfg = make_config(grid_shape=scenarios.SCENARIO_GRID[name], t_max=t_max)
    params = make_params()
    worlds = world.fit_capacity(scenarios.scenario_batch(name, range(100, 116)))
    keys = jax.random.split(jax.random.key(1), 16)
    runs = {}
    for flat in (True, False):
        monkeypatch.setattr(geometry, "FLAT_PRIMITIVES", flat)
        runs[flat] = jax.jit(
            lambda w, k: metrics.batch_run_metrics(
                cfg,
                jax.vmap(lambda w1, k1: sim.rollout(params, cfg, w1, k1))(w, k),
                w.starts,
                w.goal,
            )  # fmt: skip
        )(worlds, keys)
    got, want = runs[True], runs[False]
    for f in ("success", "arrived", "collision", "obstacle_collision", "interagent_collision"):
        np.testing.assert_array_equal(np.asarray(getattr(got, f)), np.asarray(getattr(want, f)))
    assert bool(jnp.all(want.arrived))
    tolerance = {"time_to_goal": 1.0, "D": 0.1, "CS": 0.05, "AV": 0.1, "min_obstacle": 0.05}
    for f, tol in tolerance.items():
        np.testing.assert_allclose(np.asarray(getattr(got, f)), np.asarray(getattr(want, f)),
                                   rtol=0, atol=tol, err_msg=f)  # fmt: skip
    mean = lambda r: float(jnp.mean(r.min_interagent))  # noqa: E731
    assert abs(mean(got) - mean(want)) < 0.2


def test_reference_geometry_is_selected_by_the_environment():
    code = "from goflock_jax import geometry; print(geometry.FLAT_PRIMITIVES)"
    flags = {}
    for value in ("1", "0"):
        env = {**os.environ, "GOFLOCK_REFERENCE_GEOMETRY": value}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
        flags[value] = out.stdout.strip()
    assert flags == {"1": "False", "0": "True"}


@pytest.mark.parametrize("name", ["pillars", "wall"])
def test_dropped_kinds_give_the_same_queries(name):
    """With the kinds no world of the batch uses dropped to 0 slots (pillars: the ellipsoid;
    wall: all but the boxes), the signed distance and the nearest point equal those over the
    full capacity bit for bit (the rollouts: `test_known_pipeline_with_index_equals_exhaustive_
    bitwise`), and the dropped kinds were really unused (float64 NumPy distances unchanged)."""
    worlds = scenarios.scenario_batch(name, range(3))
    fitted = world.fit_capacity(worlds, drop_unused=True)
    used = [bool(np.asarray(m).any()) for m in (worlds.box_mask, worlds.cyl_mask, worlds.ell_mask)]
    assert [c > 0 for c in fitted.capacity] == used
    rng = np.random.default_rng(2)
    lo, hi = np.asarray(worlds.bounds[0])
    pts = jnp.asarray(rng.uniform(lo, hi, (64, 3)), jnp.float32)
    run = jax.jit(
        jax.vmap(lambda w: jax.vmap(lambda p: geometry.nearest_obstacle_point(w, p))(pts))
    )
    for a, b in zip(run(worlds), run(fitted), strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    one = world.world_at(fitted, 0)
    np.testing.assert_array_equal(
        geometry.np_signed_distance(one, np.asarray(pts)),
        geometry.np_signed_distance(world.world_at(worlds, 0), np.asarray(pts)),
    )


DEFAULTS = default_physics()


@pytest.mark.slow
def test_groups_of_scenarios_equal_one_vmap():
    """20 pillar scenarios as vmapped groups of 16 + 4 (the known map's "auto" on the CPU) and
    as one vmap: the same trajectories (pos, vel, active, w1, min_obstacle) bit for bit; the
    recorded minimum inter-agent distance within 2 float32 ulps (XLA vectorises the pairwise
    norms differently at another batch width; it is a reduction of the same positions)."""
    cfg = make_config(grid_shape=scenarios.SCENARIO_GRID["pillars"], t_max=3.0)
    params = make_params()
    worlds = world.fit_capacity(scenarios.scenario_batch("pillars", range(20)), drop_unused=True)
    keys = jax.random.split(jax.random.key(4), 20)
    runs = {}
    for loop in ("groups", "vmap"):
        c = with_settings(cfg, scenario_loop=loop)
        run = jax.jit(lambda w, k, c=c: sim.rollout_scenarios(params, DEFAULTS, c, w, k, False))
        runs[loop] = run(worlds, keys)
    for field in ("pos", "vel", "active", "min_obstacle", "w1"):
        a, b = (np.asarray(getattr(runs[k], field)) for k in ("groups", "vmap"))
        assert a.tobytes() == b.tobytes(), field
    a, b = (np.asarray(runs[k].min_interagent) for k in ("groups", "vmap"))
    np.testing.assert_array_max_ulp(a, b, maxulp=2)
