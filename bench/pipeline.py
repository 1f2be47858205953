"""Benchmark the full depth-perception pipeline (raycast -> voxel map -> plan -> APF + dynamics).

    python bench/pipeline.py [--quick] [--batches 1,64,256] [--scenarios forest,pillars]
                             [--t-max 20] [--numpy-seconds T] [--devices 2] [--json FILE]

For each scenario (``forest``, ``pillars``; 9 drones, default camera 64 x 48, 5 Hz perception,
30 Hz navigation, point mass) and batch size it reports:

* drone-seconds simulated per wall-clock second of the studies' chunk runner
  (``parallel.chunk_runner``: ``sim.rollout`` with ``perception="depth"``, drone-seconds = 9 x
  the simulated time of every scenario, counting each scenario until it ends or ``--t-max``),
  the batch split over ``--devices`` host devices (``--xla_force_host_platform_device_count``,
  one per core) with ``shard_map``;
* compile time (first call minus a timed call) and peak resident memory (``ru_maxrss``, of the
  whole process so far);
* the share of time in each stage, measured by jitted stage functions vmapped over the same
  batch on the same inputs (the drones' states after 2 s of flight): raycast (depth images),
  voxelise (fusion + inflation), plan (wavefront, w1 and the w2/w3/w4 map queries), APF +
  dynamics (the 6 navigation ticks of one perception period);
* a plain NumPy implementation of the same per-drone pipeline, looped in Python over drones and
  ticks (what one ROS node per drone amounts to), timed on ``--numpy-seconds`` (default
  ``--t-max``) of flight of one forest scenario, and the ratio of the batch-256 forest figure to
  it.

``--json FILE`` writes every figure; top-level ``drone_seconds_per_second`` (forest, 9 drones x
the largest batch) and ``vs_numpy_loop``. ``--quick``: batches 1,8, t_max 6 s, forest only.
"""

from __future__ import annotations

import argparse
import itertools
import json
import resource
import sys
import time


def _parse():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="batches 1,8, t_max 6 s, forest only")
    ap.add_argument("--batches", default="1,64,256")
    ap.add_argument("--scenarios", default="forest,pillars")
    ap.add_argument("--t-max", type=float, default=20.0, help="simulated seconds per rollout")
    ap.add_argument(
        "--numpy-seconds", type=float, default=None,
        help="NumPy loop flight (s; default: --t-max, the same flights as the JAX runs)",
    )  # fmt: skip
    ap.add_argument("--devices", type=int, default=2, help="host devices (cores) to shard over")
    ap.add_argument("--no-stages", action="store_true")
    ap.add_argument("--json", default=None, metavar="FILE")
    a = ap.parse_args()
    if a.quick:
        a.batches, a.scenarios, a.t_max = "1,8", "forest", 6.0
    if a.numpy_seconds is None:
        a.numpy_seconds = a.t_max
    return a


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None:  # the goflock command's XLA flags: the device count, batch identity
    import goflock_jax

    goflock_jax.use_all_cores(ARGS.devices)


import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from goflock_jax import (  # noqa: E402
    depth_perception,
    geometry,  # noqa: E402
    grid_astar,
    numerics,
    parallel,
    registry,
    scenarios,  # noqa: E402
    sim,
)
from goflock_jax import occupancy as occ_lib  # noqa: E402
from goflock_jax import raycast_depth as rd  # noqa: E402
from goflock_jax import world as world_lib  # noqa: E402
from goflock_jax.dynamics import point_mass_step  # noqa: E402
from goflock_jax.params import Config, make_config, make_params, with_settings  # noqa: E402
from goflock_jax.physics import PHYSICS_DEFAULTS as PHYSICS  # noqa: E402

N_AGENTS = 9


def maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def make_cfg(scenario: str, t_max: float) -> Config:
    return make_config(
        perception="depth", t_max=t_max, grid_shape=scenarios.SCENARIO_GRID[scenario]
    )


def worlds_for(scenario: str, n: int):
    kw = (lambda i: {"layout": i % 2}) if scenario == "forest" else (lambda i: {})
    return world_lib.stack_worlds(
        [scenarios.SCENARIOS[scenario](1000 + i, n_agents=N_AGENTS, **kw(i)) for i in range(n)]
    )


def time_call(fn, *args, reps=1):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return first, best, out


# ---------------------------------------------------------------------------------------------
# Full pipeline


def bench_rollout(scenario, batch, t_max, devices):
    params = make_params(phi_max=2.0)
    cfg = make_cfg(scenario, t_max)
    n_dev = len(devices) if batch % len(devices) == 0 else 1
    # The studies' own runner: the batch split over the devices with shard_map, each device
    # running its scenarios one after another (Config.scenario_loop "auto" = map for depth).
    runner = parallel.chunk_runner(cfg, n_dev)
    worlds = worlds_for(scenario, batch)
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(batch)])
    first, best, (_, traj) = time_call(runner, params, worlds, keys)
    active = np.asarray(traj.active)  # [B, T]
    drone_s = float(active.sum()) * N_AGENTS / cfg.nav_hz
    return {
        "batch": batch,
        "devices": n_dev,
        "wall_s": best,
        "compile_s": max(first - best, 0.0),
        "drone_seconds": drone_s,
        "drone_seconds_per_second": drone_s / best,
        "maxrss_mib": maxrss_mib(),
        "mean_flight_s": float(active.sum(1).mean()) / cfg.nav_hz,
    }


# ---------------------------------------------------------------------------------------------
# Stages (same inputs: the state after 2 s of flight)


def stage_inputs(scenario, batch):
    params = make_params(phi_max=2.0)
    cfg = make_cfg(scenario, 2.0)
    worlds = worlds_for(scenario, batch)
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(batch)])

    @jax.jit
    def warm(worlds, keys):
        def one(w, k):
            traj = sim.rollout(params, cfg, w, k)
            pos, vel = traj.pos[-1], traj.vel[-1]
            state = depth_perception.init(params, cfg, w, k)
            state, _, _ = depth_perception.update(params, cfg, w, state, pos, vel, k)
            return pos, vel, state

        return jax.vmap(one)(worlds, keys)

    pos, vel, state = warm(worlds, keys)
    return params, cfg, worlds, keys, pos, vel, state


def bench_stages(scenario, batch):
    params, cfg, worlds, keys, pos, vel, state = stage_inputs(scenario, batch)
    cam, cell = cfg.camera, cfg.planner.grid_cell
    m = N_AGENTS
    rot = jax.vmap(jax.vmap(rd.yaw_pitch_rotation))(state.yaw)

    def per_drone(fn):
        return jax.jit(jax.vmap(lambda w, *xs: jax.vmap(lambda *x: fn(w, *x))(*xs)))

    def raycast(w, i, p, r, allpos):
        others = jnp.arange(m) != i  # level: point-mass cameras turn about z only
        return depth_perception.render(cfg, w, p, r, allpos, others, keys[0], level=True)

    @per_drone
    def voxelise(w, lo, org, depth, p, r):
        lo = depth_perception.integrate_projective(lo, org, cell, depth, cam, p, r)
        free = ~depth_perception.blocked_cells(
            lo > 0, params.delta, cell, cfg.planner.inflate_max_cells
        )
        return lo, free

    @per_drone
    def plan(w, lo, org, free, p):
        goal_cell = grid_astar.world_to_cell(w.goal, org, cell)
        seed = grid_astar.goal_seed(cfg.depth.map_shape, goal_cell, free=free)
        dist, conv, rounds = depth_perception.plan_distance(
            free, seed, jnp.full(cfg.depth.map_shape, jnp.inf), cfg.planner.wavefront_rounds
        )
        res = grid_astar.select_w1(
            free, dist, grid_astar.world_to_cell(p, org, cell), goal_cell, cfg.planner.path_steps,
            grid_astar.los_samples(cfg.depth.map_shape),
        )  # fmt: skip
        w1 = grid_astar.cell_to_world(res.w1_cell, org, cell)
        occ = lo > 0
        w2 = occ_lib.nearest_occupied(occ, org, cell, p).point
        seg = occ_lib.segment_nearest_occupied(occ, org, cell, p, w1, cfg.planner.segment_samples)
        return w1, w2, seg.w3, rounds

    @jax.jit
    def apf_dyn(worlds, pos, vel, percepts):
        def one(w, pos, vel, pc):
            def tick(c, _):
                p, v = c
                cmd = registry.flock_velocities(
                    params, "goflock", cfg.n_neighbours, p, v, pc, w.goal
                )
                p, v = point_mass_step(
                    p, v, cmd, cfg.dt, PHYSICS["vel_time_constant"], PHYSICS["max_accel"]
                )
                return (p, v), sim.min_obstacle_distance(w, p) + sim.min_pairwise_distance(p)

            return jax.lax.scan(tick, (pos, vel), None, length=cfg.perception_period)

        return jax.vmap(one)(worlds, pos, vel, percepts)

    idx = jnp.broadcast_to(jnp.arange(m), (batch, m))
    ray_fn = jax.jit(
        jax.vmap(lambda w, i, p, r, ap: jax.vmap(lambda *x: raycast(w, *x, ap))(i, p, r))
    )
    out = {}
    _, t, depth = time_call(ray_fn, worlds, idx, pos, rot, pos, reps=2)
    out["raycast"] = t
    _, t, (lo, free) = time_call(voxelise, worlds, state.log_odds, state.origin, depth, pos, rot,
                                 reps=2)  # fmt: skip
    out["voxelise"] = t
    _, t, (w1, w2, w3, rounds) = time_call(plan, worlds, lo, state.origin, free, pos, reps=2)
    out["plan"] = t

    def percept_fn(w, s, p, v, k):
        return depth_perception.update(params, cfg, w, s, p, v, k)[1]

    _, _, percepts = time_call(jax.jit(jax.vmap(percept_fn)), worlds, state, pos, vel, keys)
    _, t, _ = time_call(apf_dyn, worlds, pos, vel, percepts, reps=2)
    out["apf_dynamics"] = t
    total = sum(out.values())
    return {
        "batch": batch,
        "seconds_per_period": out,
        "share": {k: v / total for k, v in out.items()},
        "plan_rounds_mean": float(np.mean(np.asarray(rounds))),
        "plan_rounds_max": int(np.max(np.asarray(rounds))),
    }


def bench_warm_start(scenario, batch, t_max):
    """Plan rounds and rollout time with and without the warm start (same batch)."""
    params = make_params(phi_max=2.0)
    res = {}
    for warm in (False, True):
        cfg = with_settings(make_cfg(scenario, t_max), warm_start=warm)
        worlds = worlds_for(scenario, batch)
        keys = jnp.stack([jax.random.PRNGKey(i) for i in range(batch)])

        @jax.jit
        def run(worlds, keys, cfg=cfg):
            def one(w, k):
                def body(carry, kk):
                    state, pos, vel = carry
                    state, pc, _ = depth_perception.update(params, cfg, w, state, pos, vel, kk)
                    return (state, pos + 0.4 * numerics.safe_unit(pc.w1 - pos), vel), state.rounds

                s0 = depth_perception.init(params, cfg, w, k)
                ks = jax.random.split(k, int(t_max * cfg.perception_hz))
                return jax.lax.scan(body, (s0, w.starts, jnp.zeros_like(w.starts)), ks)[1]

            return jax.vmap(one)(worlds, keys)

        _, t, rounds = time_call(run, worlds, keys)
        r = np.asarray(rounds)
        res["warm" if warm else "cold"] = {
            "wall_s": t, "rounds_mean": float(r.mean()), "rounds_max": int(r.max()),
            "rounds_batch_max_mean": float(r.max(axis=(0, 2)).mean()),
        }  # fmt: skip
    return res


# ---------------------------------------------------------------------------------------------
# NumPy reference: the same per-drone pipeline, one drone at a time in Python


class NumpyPipeline:
    """Plain NumPy port of depth_perception + apf + point mass for one scenario (float64)."""

    def __init__(self, params, cfg: Config, world):
        self.cfg, self.cam = cfg, cfg.camera
        names = ("phi_n", "phi_g", "phi_o", "tau", "sigma_s", "beta", "phi_max", "delta")
        self.p = {k: float(getattr(params, k)) for k in names}
        self.prims = {
            k: np.asarray(v, np.float64) for k, v in rd._generic_primitives(world).items()
        }
        self.goal = np.asarray(world.goal, np.float64)
        self.rays = rd._camera_rays_np(self.cam).astype(np.float64)
        m = world.starts.shape[0]
        self.pos = np.asarray(world.starts, np.float64).copy()
        self.vel = np.zeros_like(self.pos)
        self.shape = cfg.depth.map_shape
        self.cell = cfg.planner.grid_cell
        self.centre = np.asarray(self.shape) // 2
        self.lo = [np.zeros(self.shape) for _ in range(m)]
        self.origin = [(np.floor(q / self.cell) - self.centre) * self.cell for q in self.pos]
        tg = self.goal[None, :2] - self.pos[:, :2]
        self.yaw = np.arctan2(tg[:, 1], tg[:, 0])
        self.w1 = np.tile(self.goal, (m, 1))
        r = max(self.p["delta"] / self.cell - 0.01, 0.0)
        rr = int(np.floor(r + 1e-3))
        g = np.arange(-rr - 1, rr + 2)
        o = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
        ext = np.maximum(np.abs(o) - 1, 0)
        self.struct = o[(ext**2).sum(-1) <= r * r + 1e-3]

    # -- raycast
    def render(self, pos, rot):
        pr, cam = self.prims, self.cam
        rel = pr["c"] - pos
        dist = np.linalg.norm(rel, axis=-1) - pr["rad"]
        cc = rel @ rot
        th, tv = cam.tan_half_h, cam.tan_half_v
        nh, nv = np.sqrt(1 + th * th), np.sqrt(1 + tv * tv)
        outside = (
            ((cc[:, 1] - th * cc[:, 0]) / nh > pr["rad"])
            | ((-cc[:, 1] - th * cc[:, 0]) / nh > pr["rad"])
            | ((cc[:, 2] - tv * cc[:, 0]) / nv > pr["rad"])
            | ((-cc[:, 2] - tv * cc[:, 0]) / nv > pr["rad"])
        )
        usable = pr["mask"].astype(bool) & ~outside & (dist <= cam.max_ray_range)
        idx = np.flatnonzero(usable)
        idx = idx[np.argsort(dist[idx])[: cam.max_primitives]]
        dirs = self.rays.reshape(-1, 3) @ rot.T
        t = np.full(dirs.shape[0], np.inf)
        for k in idx:  # one primitive at a time, as the JAX CPU path
            t = np.minimum(t, self._intersect(k, pos, dirs))
        z = t.reshape(cam.height, cam.width) * self.rays[..., 0]
        return np.where((z >= cam.near) & (z <= cam.far), z, np.inf)

    def _intersect(self, k, origin, dirs):
        pr = self.prims
        c, cos, sin, s, h, w = (pr[n][k] for n in ("c", "cos", "sin", "s", "h", "w"))
        rel = origin - c
        o = np.array([cos * rel[0] + sin * rel[1], -sin * rel[0] + cos * rel[1], rel[2]]) * s
        d = np.stack([cos * dirs[:, 0] + sin * dirs[:, 1], -sin * dirs[:, 0] + cos * dirs[:, 1],
                      dirs[:, 2]], -1) * s  # fmt: skip
        with np.errstate(divide="ignore", invalid="ignore"):
            dd = np.where(np.abs(d) < 1e-30, np.where(d < 0, -1e-30, 1e-30), d)
            t1, t2 = (-h - o) / dd, (h - o) / dd
            s0 = np.minimum(t1, t2).max(-1)
            s1 = np.maximum(t1, t2).min(-1)
            a = (w * d * d).sum(-1)
            b = (w * o * d).sum(-1)
            cq = (w * o * o).sum(-1) - 1.0
            if a.max() > 1e-12:
                disc = b * b - a * cq
                sq = np.sqrt(np.maximum(disc, 0))
                q0, q1 = (-b - sq) / a, (-b + sq) / a
                ok = disc >= 0
            else:
                q0, q1 = np.full_like(a, -np.inf), np.full_like(a, np.inf)
                ok = np.full(a.shape, cq <= 0)
        t0, tt1 = np.maximum(s0, q0), np.minimum(s1, q1)
        hit = ok & (t0 <= tt1) & (tt1 >= 0)
        return np.where(hit, np.where(t0 >= 0, t0, tt1), np.inf)

    # -- voxelise
    def integrate(self, lo, origin, depth, pos, rot):
        cam, cell, shape = self.cam, self.cell, self.shape
        valid = np.isfinite(depth)
        t = np.where(valid, depth, 0) / self.rays[..., 0]
        pts = pos + t[..., None] * (self.rays @ rot.T)
        vi = np.floor((pts[valid] - origin) / cell).astype(int)
        inside = np.all((vi >= 0) & (vi < shape), -1)
        hits = np.zeros(shape, bool)
        hits[tuple(vi[inside].T)] = True
        axes = [origin[a] + (np.arange(shape[a]) + 0.5) * cell - pos[a] for a in range(3)]
        cc = [sum(rot[a, k] * np.reshape(axes[a], [-1 if b == a else 1 for b in range(3)])
                  for a in range(3)) for k in range(3)]  # fmt: skip
        xc, yc, zc = cc
        front = xc > 1e-3
        xs = np.where(front, xc, 1.0)
        col = np.floor((-(yc / xs) / cam.tan_half_h + 1) * 0.5 * cam.width).astype(int)
        row = np.floor((-(zc / xs) / cam.tan_half_v + 1) * 0.5 * cam.height).astype(int)
        inside = front & (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
        zp = np.where(valid, depth, -np.inf)[np.clip(row, 0, cam.height - 1),
                                              np.clip(col, 0, cam.width - 1)]  # fmt: skip
        miss = inside & (xc < zp - cell)
        d = np.where(hits, occ_lib.L_HIT, np.where(miss, occ_lib.L_MISS, 0.0))
        return np.clip(lo + d, occ_lib.L_MIN, occ_lib.L_MAX)

    def blocked(self, occ):
        out = np.zeros_like(occ)
        pad = np.pad(occ, 3)
        n = occ.shape
        for i, j, k in self.struct:
            out |= pad[3 + i : 3 + i + n[0], 3 + j : 3 + j + n[1], 3 + k : 3 + k + n[2]]
        return out

    # -- plan
    @staticmethod
    def _relax(prev, cur, fr, full):
        if full:
            pb = np.pad(prev, ((0, 0), (1, 1)), constant_values=np.inf)
            q1 = np.minimum(pb[:, :-2], pb[:, 2:])
            q0p = np.pad(prev, ((1, 1), (0, 0)), constant_values=np.inf)
            q1p = np.pad(q1, ((1, 1), (0, 0)), constant_values=np.inf)
            q0a, q1a = np.minimum(q0p[:-2], q0p[2:]), np.minimum(q1p[:-2], q1p[2:])
            cand = np.minimum(np.minimum(prev + 1, q1 + np.sqrt(2)),
                              np.minimum(q0a + np.sqrt(2), q1a + np.sqrt(3)))  # fmt: skip
        else:
            cand = prev + 1
        return np.where(fr, np.minimum(cur, cand), np.inf)

    def _sweep(self, d, fr, full):
        for order in (range(d.shape[0]), range(d.shape[0] - 1, -1, -1)):
            prev = np.full(d.shape[1:], np.inf)
            for i in order:
                d[i] = self._relax(prev, d[i], fr[i], full)
                prev = d[i]
        return d

    @staticmethod
    def _bellman(d, free, seed):
        """26-neighbour Jacobi relaxation (the convergence test, as grid_astar's)."""
        p = np.pad(d, 1, constant_values=np.inf)
        best = np.minimum(d, seed)
        n = d.shape
        for o in itertools.product((-1, 0, 1), repeat=3):
            if o != (0, 0, 0):
                sl = p[1 + o[0] : 1 + o[0] + n[0], 1 + o[1] : 1 + o[1] + n[1],
                       1 + o[2] : 1 + o[2] + n[2]]  # fmt: skip
                best = np.minimum(best, sl + np.sqrt(np.abs(o).sum()))
        return np.where(free, best, np.inf)

    def wavefront(self, free, seed):
        free = free | np.isfinite(seed)
        d = np.where(free, seed, np.inf)
        relaxed = self._bellman(d, free, seed)
        for _ in range(self.cfg.planner.wavefront_rounds):
            if np.array_equal(relaxed, d):
                break
            d = self._sweep(relaxed, free, True)
            d = self._sweep(d.transpose(1, 0, 2).copy(), free.transpose(1, 0, 2), True)
            d = d.transpose(1, 0, 2)
            d = self._sweep(d.transpose(2, 0, 1).copy(), free.transpose(2, 0, 1), False)
            d = d.transpose(1, 2, 0).copy()
            relaxed = self._bellman(d, free, seed)
        return d

    def goal_seed(self, free, gcell):
        shape = self.shape
        g = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
        if np.all((gcell >= -0.5) & (gcell < np.asarray(shape) - 0.5)):
            s = np.full(shape, np.inf)
            s[tuple(np.floor(gcell + 0.5).astype(int))] = 0.0
            return s
        border = np.zeros(shape, bool)
        border[[0, -1]] = border[:, [0, -1]] = border[:, :, [0, -1]] = True
        return np.where(border & free, np.linalg.norm(g - gcell, axis=-1), np.inf)

    def los(self, free, a, b, skip=0.0):
        n = grid_astar.los_samples(self.cfg.depth.map_shape)
        t = np.linspace(0, 1, n)
        idx = np.floor(a + t[:, None] * (b - a) + 0.5).astype(int)
        inb = np.all((idx >= 0) & (idx < self.shape), -1)
        ic = np.clip(idx, 0, np.asarray(self.shape) - 1)
        return bool(np.all(free[tuple(ic.T)] | ~inb | (t < skip)))

    def select_w1(self, free, dist, acell, gcell):
        shape = np.asarray(self.shape)
        start = np.clip(np.floor(acell + 0.5).astype(int), 0, shape - 1)
        skip = 0.0 if free[tuple(start)] else 1.5
        inside = np.all((gcell >= -0.5) & (gcell < shape - 0.5))
        lenf = lambda tgt: max(np.linalg.norm(tgt - acell), 1e-6)  # noqa: E731
        if inside and self.los(free, acell, gcell, skip / lenf(gcell)):
            return gcell, True
        dp = np.pad(dist, 2, constant_values=np.inf)
        offs, cost = grid_astar._OFFS26, grid_astar._COST26
        c = start
        if not np.isfinite(dist[tuple(c)]):
            o5, c5 = grid_astar._OFFS125, grid_astar._COST125
            sc = dp[tuple((c + o5 + 2).T)] + c5
            k = np.argmin(sc)
            c = c + o5[k] if np.isfinite(sc[k]) else c
        path = [start, c]
        for _ in range(self.cfg.planner.path_steps - 1):
            dn = dp[tuple((c + offs + 2).T)]
            k = np.argmin(dn + cost)
            if dn[k] < dp[tuple(c + 2)]:
                c = c + offs[k]
            path.append(c)
        if not np.isfinite(dp[tuple(path[-1] + 2)]):
            return gcell, False
        best = 1
        for k, q in enumerate(path):
            if not self.los(free, acell, q.astype(float), skip / lenf(q)):
                break
            best = k
        return path[max(best, 1)].astype(float), False

    @staticmethod
    def nearest_cube(occ, origin, cell, q):
        """Nearest occupied-cube point to q (brute force over occupied voxels)."""
        idx = np.argwhere(occ)
        if len(idx) == 0:
            return q + np.array([1e6, 0, 0]), 1e6
        lo = origin + idx * cell
        pt = np.clip(q, lo, lo + cell)
        d = np.linalg.norm(pt - q, axis=-1)
        k = np.argmin(d)
        return pt[k], d[k]

    # -- one perception update of one drone
    def perceive(self, i):
        cfg, cell, p = self.cfg, self.cell, self.pos[i]
        v, w1p = self.vel[i], self.w1[i]
        fast = np.sum(v[:2] ** 2) > PHYSICS["heading_min_speed"] ** 2
        dd = v[:2] if fast else (w1p[:2] - p[:2])
        err = np.mod(np.arctan2(dd[1], dd[0]) - self.yaw[i] + np.pi, 2 * np.pi) - np.pi
        self.yaw[i] = np.mod(self.yaw[i] + PHYSICS["heading_gain"] * err + np.pi, 2 * np.pi) - np.pi
        cy, sy = np.cos(self.yaw[i]), np.sin(self.yaw[i])
        rot = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
        here = np.floor((p - self.origin[i]) / cell).astype(int) - self.centre
        if np.any(np.abs(here) > np.minimum(cfg.depth.recenter_margin, self.centre - 1)):
            lo = np.zeros(self.shape)
            src = [slice(max(h, 0), n + min(h, 0)) for h, n in zip(here, self.shape, strict=True)]
            dst = [slice(max(-h, 0), n - max(h, 0)) for h, n in zip(here, self.shape, strict=True)]
            lo[tuple(dst)] = self.lo[i][tuple(src)]
            self.lo[i], self.origin[i] = lo, self.origin[i] + here * cell
        depth = self.render(p, rot)
        self.lo[i] = self.integrate(self.lo[i], self.origin[i], depth, p, rot)
        occ = self.lo[i] > 0
        free = ~self.blocked(occ)
        org = self.origin[i]
        gcell = (self.goal - org) / cell - 0.5
        dist = self.wavefront(free, self.goal_seed(free, gcell))
        w1c, vis = self.select_w1(free, dist, (p - org) / cell - 0.5, gcell)
        w1 = self.goal if vis else org + (w1c + 0.5) * cell
        vis = vis and np.linalg.norm(self.goal - p) <= self.cam.far
        w2, _ = self.nearest_cube(occ, org, cell, p)
        s = np.linspace(0, 1, cfg.planner.segment_samples)
        best = (np.inf, None)
        for q in p + s[:, None] * (w1 - p):
            pt, d = self.nearest_cube(occ, org, cell, q)
            if d < best[0]:
                best = (d, pt)
        w3 = best[1] if best[1] is not None else p + np.array([1e6, 0, 0])
        ab = w1 - p
        w4 = p + np.clip(np.dot(w3 - p, ab) / max(np.dot(ab, ab), 1e-12), 0, 1) * ab
        self.w1[i] = w1
        return dict(w1=w1, w2=w2, w3=w3, w4=w4, goal_visible=vis)

    # -- APF + dynamics, one tick of one drone
    def command(self, i, pc):
        P, p = self.p, self.pos[i]

        def unit(x):
            n = np.linalg.norm(x, axis=-1, keepdims=True)
            return np.where(n > 1e-6, x / np.maximum(n, 1e-12), 0.0)

        d2 = np.sum((self.pos - p) ** 2, -1)
        d2[i] = np.inf
        nb = self.pos[np.argsort(d2)[: self.cfg.n_neighbours]]
        tgt = self.goal if pc["goal_visible"] else pc["w1"]
        rel = tgt - p
        v_goal = min(P["phi_g"] * np.linalg.norm(rel), P["phi_g"]) * unit(rel)
        rn = p - nb
        err = P["tau"] - np.linalg.norm(rn, axis=-1)
        v_nbr = np.where(
            (np.abs(err) > P["beta"])[:, None], P["phi_n"] * err[:, None] * unit(rn), 0
        )
        r34, r2 = pc["w4"] - pc["w3"], p - pc["w2"]
        if min(np.linalg.norm(r34), np.linalg.norm(r2)) < P["sigma_s"]:
            n = unit(r34)
            v_nbr = v_nbr - (v_nbr @ n)[:, None] * n
        push = lambda r: max(P["sigma_s"] - np.linalg.norm(r), 0) / P["sigma_s"] * unit(r)  # noqa: E731
        v = v_goal + v_nbr.sum(0) + P["phi_o"] * (push(r34) + push(r2))
        sp = np.linalg.norm(v)
        return v * min(1.0, P["phi_max"] / max(sp, 1e-12))

    def run(self, seconds):
        cfg = self.cfg
        for _ in range(int(round(seconds * cfg.perception_hz))):
            pcs = [self.perceive(i) for i in range(len(self.pos))]
            for _ in range(cfg.perception_period):
                cmds = np.stack([self.command(i, pcs[i]) for i in range(len(self.pos))])
                for i in range(len(self.pos)):  # point mass, one drone at a time
                    a = (cmds[i] - self.vel[i]) / PHYSICS["vel_time_constant"]
                    a *= min(1.0, PHYSICS["max_accel"] / max(np.linalg.norm(a), 1e-12))
                    nv = self.vel[i] + a * cfg.dt
                    self.pos[i] = self.pos[i] + 0.5 * (self.vel[i] + nv) * cfg.dt
                    self.vel[i] = nv
                geometry.np_signed_distance(self._world, self.pos)  # collision check
        return self.pos


def bench_numpy(seconds):
    params = make_params(phi_max=2.0)
    cfg = make_cfg("forest", seconds)
    world = scenarios.forest(1000, layout=0, n_agents=N_AGENTS)
    ref = NumpyPipeline(params, cfg, world)
    ref._world = world
    t0 = time.perf_counter()
    ref.run(seconds)
    wall = time.perf_counter() - t0
    # the same flight in JAX (one scenario) for a sanity check of the port
    traj = jax.jit(sim.rollout, static_argnums=1)(params, cfg, world, jax.random.PRNGKey(0))
    n = int(round(seconds * cfg.nav_hz))
    gap = float(np.max(np.linalg.norm(np.asarray(traj.pos[n - 1]) - ref.pos, axis=-1)))
    return {
        "seconds_simulated": seconds,
        "wall_s": wall,
        "drone_seconds_per_second": N_AGENTS * seconds / wall,
        "max_final_position_gap_vs_jax_m": gap,
    }


def main():
    args = ARGS
    devices = jax.devices()[: args.devices]
    batches = [int(b) for b in args.batches.split(",")]
    res = {"devices": [str(d) for d in devices], "rollout": {}, "stages": {}, "t_max": args.t_max}
    print(f"devices: {len(devices)} ({jax.devices()[0].platform}), t_max {args.t_max} s")
    print(f"{'scenario':<9}{'batch':>6}{'drone-s/s':>11}{'wall s':>8}{'compile s':>10}"
          f"{'maxrss MiB':>11}")  # fmt: skip
    for sc in args.scenarios.split(","):
        res["rollout"][sc] = []
        for b in batches:
            r = bench_rollout(sc, b, args.t_max, devices)
            res["rollout"][sc].append(r)
            print(f"{sc:<9}{b:>6}{r['drone_seconds_per_second']:>11.1f}{r['wall_s']:>8.2f}"
                  f"{r['compile_s']:>10.1f}{r['maxrss_mib']:>11.0f}", flush=True)  # fmt: skip
    if not args.no_stages:
        b = min(max(batches), 64)
        for sc in args.scenarios.split(","):
            st = bench_stages(sc, b)
            res["stages"][sc] = st
            shares = "  ".join(f"{k} {100 * v:.0f}%" for k, v in st["share"].items())
            print(f"stages {sc} batch {b}: {shares}  (plan rounds mean "
                  f"{st['plan_rounds_mean']:.2f}, max {st['plan_rounds_max']})")  # fmt: skip
        ws = bench_warm_start("forest", min(max(batches), 16), min(args.t_max, 10.0))
        res["warm_start"] = ws
        print(f"warm start (forest, perception only): cold {ws['cold']['wall_s']:.2f} s "
              f"rounds {ws['cold']['rounds_mean']:.2f} | warm {ws['warm']['wall_s']:.2f} s "
              f"rounds {ws['warm']['rounds_mean']:.2f} (batch-max per update: cold "
              f"{ws['cold']['rounds_batch_max_mean']:.2f}, warm "
              f"{ws['warm']['rounds_batch_max_mean']:.2f})")  # fmt: skip
    npres = bench_numpy(args.numpy_seconds)
    res["numpy_loop"] = npres
    gap = npres["max_final_position_gap_vs_jax_m"]
    print(f"numpy per-drone loop: {npres['drone_seconds_per_second']:.2f} drone-s/s "
          f"(final-position gap vs JAX {gap:.3f} m)")  # fmt: skip
    top = res["rollout"].get("forest", next(iter(res["rollout"].values())))[-1]
    res["drone_seconds_per_second"] = top["drone_seconds_per_second"]
    res["batch_of_headline"] = top["batch"]
    res["vs_numpy_loop"] = top["drone_seconds_per_second"] / npres["drone_seconds_per_second"]
    print(f"forest batch {top['batch']}: {res['drone_seconds_per_second']:.1f} drone-s/s = "
          f"{res['vs_numpy_loop']:.0f}x the NumPy loop")  # fmt: skip
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
