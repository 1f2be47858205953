"""NaN census: fly many random scenarios and count those that produced a non-finite value.

    python bench/census.py --scenarios 10000 --out /tmp/census [--t-max 2] [--chunk 16]
                           [--seed 0] [--json docs/census.json]

Scenario i (of ``--scenarios``) is drawn from ``numpy.random.default_rng([seed, i])``:

* perception: known map for even i, depth camera for odd i;
* drones: one of BUCKETS (1 to 40), cycling with i // 2, so every (perception, drone count)
  group is one static shape and compiles once;
* world: bounds of random extent (up to the grid's 40 x 24 x 8 m), 0-6 boxes (random yaw),
  0-4 cylinders (some "infinitely tall"), 0-3 ellipsoids, starts and goal drawn at random
  (some on the bounds' faces), rejected until ``world.validate_world`` accepts it;
* gains anywhere in their allowed ranges: φn, φo, β sometimes exactly 0, log-uniform over four
  decades otherwise; τ, σs, φmax, φg log-uniform; β < τ; δ up to the depth backend's static
  bound (inflate_max_cells cells) for depth, up to 2 m for the known map;
* controller goflock, point mass, ``--t-max`` seconds (short flights: the census is about
  values, not arrival), one gains set per scenario (``batch_rollout(batched_params=True)``).

A scenario counts as non-finite when any value of its Trajectory (pos, vel, w1, min_obstacle,
min_interagent except the +inf of a single drone) or of its RunMetrics (D, CS, AV,
min_obstacle, min_interagent likewise, time_to_goal except +inf when the flock did not arrive)
is NaN or infinite. Chunks are appended to OUT/chunks.jsonl as they finish (a rerun with the
same OUT continues); groups are visited round robin, so a census stopped early still covers
every group. ``--json`` writes the summary (counts per group, the non-finite scenarios, wall
time, machine).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from goflock_jax import (  # noqa: E402
    geometry,  # noqa: E402
    metrics,
    sim,
)
from goflock_jax import world as world_lib  # noqa: E402
from goflock_jax.params import Config, make_config  # noqa: E402
from goflock_jax.types import Params  # noqa: E402

BUCKETS = (1, 2, 4, 9, 20, 40)
PERCEPTIONS = ("known", "depth")
CELL = 0.5
MAX_EXTENT = (40.0, 24.0, 8.0)
GRID = tuple(int(round(e / CELL)) for e in MAX_EXTENT)
CAPACITY = (6, 4, 3)
CLEARANCE = 0.3


def free_points(rng, probe, n: int, region_lo, region_hi):
    """n points of the box [region_lo, region_hi] (a tenth moved onto a face of the world's
    bounds) with CLEARANCE + 5 cm from every obstacle of ``probe`` and from each other, or
    None."""
    lo, hi = np.asarray(probe.bounds, np.float64)
    cand = rng.uniform(region_lo, region_hi, (max(400, 40 * n), 3))
    face = rng.uniform(size=len(cand)) < 0.1
    axis = rng.integers(0, 3, len(cand))
    side = np.where(rng.uniform(size=len(cand)) < 0.5, lo[axis], hi[axis])
    cand[face, axis[face]] = side[face]
    margin = CLEARANCE + 0.05
    cand = cand[geometry.np_signed_distance(probe, cand) >= margin]
    pts = []
    for p in cand:
        if all(np.linalg.norm(p - q) >= margin for q in pts):
            pts.append(p)
            if len(pts) == n:
                return pts
    return None


def random_world(rng: np.random.Generator, n_agents: int):
    """A random valid world with n_agents starts (rejection sampling; see the docstring)."""
    for _ in range(1000):
        ext = np.array([rng.uniform(0.5, 1.0) * e for e in MAX_EXTENT])
        ext[2] = max(ext[2], 3.0)
        lo = rng.uniform(-20, 20, 3) * [1, 1, 0.1]
        hi = lo + ext
        boxes = [
            {"center": list(rng.uniform(lo, hi)), "size": list(rng.uniform(0.2, 0.25 * ext) + 0.2),
             "yaw": float(rng.uniform(-np.pi, np.pi))}
            for _ in range(rng.integers(0, CAPACITY[0] + 1))
        ]  # fmt: skip
        cylinders = []
        for _ in range(rng.integers(0, CAPACITY[1] + 1)):
            z = [-50.0, 50.0] if rng.uniform() < 0.5 else sorted(rng.uniform(lo[2], hi[2], 2))
            if z[1] - z[0] < 0.1:
                z[1] = z[0] + 0.1
            cylinders.append({"center": list(rng.uniform(lo[:2], hi[:2])),
                              "radius": float(rng.uniform(0.1, 2.0)), "z": list(z)})  # fmt: skip
        ellipsoids = [
            {"center": list(rng.uniform(lo, hi)), "radii": list(rng.uniform(0.2, 2.5, 3))}
            for _ in range(rng.integers(0, CAPACITY[2] + 1))
        ]
        probe = world_lib.make_world(
            boxes=boxes, cylinders=cylinders, ellipsoids=ellipsoids,
            bounds=[list(lo), list(hi)], starts=[list(lo)], goal=list(hi), capacity=CAPACITY,
        )  # fmt: skip

        span = max(np.sqrt(n_agents) * 1.5, 3.0)
        s_lo = lo.copy()
        s_hi = np.minimum(lo + [span, span, ext[2]], hi)
        starts = free_points(rng, probe, n_agents, s_lo, s_hi)
        if starts is None:
            continue
        goal = free_points(rng, probe, 1, lo, hi)
        if goal is None:
            continue
        try:
            w = world_lib.make_world(
                boxes=boxes, cylinders=cylinders, ellipsoids=ellipsoids,
                bounds=[list(lo), list(hi)], starts=[list(s) for s in starts],
                goal=list(goal[0]), capacity=CAPACITY,
            )  # fmt: skip
            return world_lib.validate_world(w, CLEARANCE)
        except ValueError:
            continue
    raise RuntimeError("no valid world in 1000 tries")


def _log_uniform(rng, lo, hi):
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def random_gains(rng: np.random.Generator, cfg: Config) -> dict[str, float]:
    """Gains anywhere in their allowed ranges (see the docstring)."""
    maybe_zero = {n: rng.uniform() < 0.15 for n in ("phi_n", "phi_o", "beta")}
    tau = _log_uniform(rng, 0.2, 20.0)
    delta_max = (
        cfg.planner.inflate_max_cells * cfg.planner.grid_cell if cfg.perception == "depth" else 2.0
    )
    return {
        "phi_n": 0.0 if maybe_zero["phi_n"] else _log_uniform(rng, 1e-2, 1e2),
        "phi_g": _log_uniform(rng, 1e-2, 1e2),
        "phi_o": 0.0 if maybe_zero["phi_o"] else _log_uniform(rng, 1e-2, 1e2),
        "tau": tau,
        "sigma_s": _log_uniform(rng, 1e-2, 1e1),
        "beta": 0.0 if maybe_zero["beta"] else float(rng.uniform(0.0, tau)),
        "phi_max": _log_uniform(rng, 1e-2, 2e1),
        "delta": float(rng.uniform(0.0, delta_max)),
    }


def group_config(perception: str, n_agents: int, t_max: float) -> Config:
    return make_config(
        perception=perception, grid_cell=CELL, grid_shape=GRID, t_max=t_max,
        n_neighbours=min(3, n_agents - 1),
    )  # fmt: skip


def non_finite(traj, m, n_agents: int) -> list[str]:
    """Names of the fields of one scenario's Trajectory / RunMetrics with a bad value."""
    bad = []
    for name in ("pos", "vel", "w1", "min_obstacle"):
        if not np.all(np.isfinite(np.asarray(getattr(traj, name)))):
            bad.append(f"traj.{name}")
    inter = np.asarray(traj.min_interagent)
    if (n_agents == 1 and not np.all(inter == np.inf)) or (
        n_agents > 1 and not np.all(np.isfinite(inter))
    ):
        bad.append("traj.min_interagent")
    for name in ("D", "CS", "AV", "min_obstacle", "duration"):
        if not np.isfinite(float(getattr(m, name))):
            bad.append(f"metrics.{name}")
    mi = float(m.min_interagent)
    if (n_agents == 1 and mi != np.inf) or (n_agents > 1 and not np.isfinite(mi)):
        bad.append("metrics.min_interagent")
    ttg = float(m.time_to_goal)
    if (bool(m.arrived) and not np.isfinite(ttg)) or (not bool(m.arrived) and ttg != np.inf):
        bad.append("metrics.time_to_goal")
    return bad


def run_chunk(ids, perception, n_agents, args):
    cfg = group_config(perception, n_agents, args.t_max)
    worlds, gains = [], []
    for i in ids:
        rng = np.random.default_rng([args.seed, i])
        worlds.append(random_world(rng, n_agents))
        gains.append(random_gains(rng, cfg))
    pad = args.chunk - len(ids)
    worlds += [worlds[-1]] * pad
    gains += [gains[-1]] * pad
    batch = world_lib.stack_worlds(worlds)
    params = Params(**{k: jnp.asarray([g[k] for g in gains], jnp.float32) for k in gains[0]})
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(args.seed), i) for i in ids] * 1
                     + [jax.random.PRNGKey(0)] * pad)  # fmt: skip
    traj = sim.batch_rollout(params, cfg, batch, keys, batched_params=True)
    m = metrics.batch_run_metrics(cfg, traj, batch.starts, batch.goal)
    out = []
    for j, i in enumerate(ids):
        one = jax.tree_util.tree_map(lambda x, j=j: x[j], (traj, m))
        bad = non_finite(*one, n_agents)
        out.append({"i": i, "bad": bad, "gains": gains[j]} if bad else {"i": i})
    return out


def summarise(records: list[dict], wall_s: float, args) -> dict:
    groups = {}
    for r in records:
        key = f"{r['perception']}-{r['n_agents']}"
        g = groups.setdefault(key, {"scenarios": 0, "non_finite": 0})
        g["scenarios"] += len(r["results"])
        g["non_finite"] += sum(1 for x in r["results"] if "bad" in x)
    failures = [
        {"scenario": x["i"], "perception": r["perception"], "n_agents": r["n_agents"],
         "fields": x["bad"], "gains": x["gains"]}
        for r in records for x in r["results"] if "bad" in x
    ]  # fmt: skip
    return {
        "command": "python bench/census.py " + " ".join(sys.argv[1:]),
        "scenarios": sum(g["scenarios"] for g in groups.values()),
        "requested": args.scenarios,
        "non_finite": len(failures),
        "t_max_s": args.t_max,
        "groups": groups,
        "failures": failures[:50],
        "wall_s": round(wall_s, 1),
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "jax": jax.__version__,
        },  # fmt: skip
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=10_000)
    ap.add_argument("--out", required=True, help="folder of chunks.jsonl (outside git)")
    ap.add_argument("--t-max", type=float, default=2.0, help="flight length (s)")
    ap.add_argument("--chunk", type=int, default=16, help="scenarios per compiled call")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, metavar="FILE", help="summary JSON")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "chunks.jsonl"
    records = [json.loads(x) for x in log.read_text().splitlines()] if log.exists() else []
    done = {x["i"] for r in records for x in r["results"]}
    wall = sum(r["wall_s"] for r in records)
    groups = [(p, n) for n in BUCKETS for p in PERCEPTIONS]
    members = {g: [] for g in groups}
    for i in range(args.scenarios):
        members[(PERCEPTIONS[i % 2], BUCKETS[(i // 2) % len(BUCKETS)])].append(i)
    chunks = {g: [ids[k : k + args.chunk] for k in range(0, len(ids), args.chunk)]
              for g, ids in members.items()}  # fmt: skip
    for c in range(max(len(v) for v in chunks.values())):
        for (perception, n_agents), parts in chunks.items():
            if c >= len(parts) or set(parts[c]) <= done:
                continue
            ids = [i for i in parts[c] if i not in done]
            t0 = time.perf_counter()
            results = run_chunk(ids, perception, n_agents, args)
            record = {"perception": perception, "n_agents": n_agents, "results": results,
                      "wall_s": time.perf_counter() - t0}  # fmt: skip
            wall += record["wall_s"]
            records.append(record)
            with log.open("a") as f:
                f.write(json.dumps(record) + "\n")
            n = sum(len(r["results"]) for r in records)
            bad = sum(1 for r in records for x in r["results"] if "bad" in x)
            print(f"{n} scenarios, {bad} non-finite, {wall:.0f} s ({perception}, {n_agents})",
                  flush=True)  # fmt: skip
            if args.json:
                Path(args.json).write_text(json.dumps(summarise(records, wall, args), indent=2))
    summary = summarise(records, wall, args)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps({k: summary[k] for k in ("scenarios", "non_finite", "wall_s")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
