"""Benchmark the known-map pipeline (perception="known": exact geometry, wavefront once, w1 per
perception tick, APF + point mass) against its floor.

    python bench/known.py [--batches 1,64,256] [--scenarios pillars,wall] [--t-max 20]
                          [--devices 2] [--no-reference] [--study-runs 768] [--only-study]
                          [--xla-default] [--repeats 3] [--json FILE]

Reports, per scenario (9 drones, 5 Hz perception, 30 Hz navigation) and batch size:

* drone-seconds simulated per wall-clock second of the studies' chunk runner
  (``parallel.chunk_runner``, the batch split over ``--devices`` host devices), the least of
  ``--repeats`` timed calls after the first (drone-seconds = 9 x the simulated time of every
  scenario until it ends or ``--t-max``); compile time (first call minus a timed call);
* at the largest batch, the same with the reference geometry formulas
  (``geometry.FLAT_PRIMITIVES = False``: boxes and cylinders over [3] vectors, bit for bit
  today's results before the component-wise formulas), measured in the same run, and the ratio;
* stage shares at batch 64 (one device, jitted stage functions vmapped over the batch, on the
  drones' states after 2 s of flight; the worlds fitted as the chunk runner fits them,
  ``world.fit_capacity``, unused kinds dropped): building the known map (rasterise +
  wavefront, once per scenario, spread over the flight's perception periods), one perception
  update (w1, w2, w3/w4; w1 alone also timed), the 6 navigation ticks of a perception period
  (APF + point mass + the per-tick distances);
* the loop forms at batch 32 (pillars, one device): the studies' while loop over periods
  vmapped, ``rollout_scan`` vmapped and the while loop under ``lax.map`` (`loop_forms`);
* the floor: the APF + point-mass tick alone with a given Percept, drone-steps per second, at
  9 drones x 256 scenarios over ``--devices`` devices, and the same with the neighbour
  selection in XLA (``kernels = "xla"``) instead of the native kernel;
* a study through the CLI, ``goflock run --scenario pillars --runs R --chunk 256`` at its own
  defaults (t_max 90 s, flights ending at arrival): drone-s per wall-s after the first chunk
  (the chunks' own times in summary.json, host work included; drone-s from runs.csv's
  durations of the runs after the first chunk), and the group occupancy (a vmapped group of
  ``sim.CPU_KNOWN_GROUP`` scenarios flies until its last one ends: mean flight over the mean
  of the groups' longest);
* peak resident memory (``ru_maxrss``), the CPU model and the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import tempfile
import time
from pathlib import Path


def _parse():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,64,256")
    ap.add_argument("--scenarios", default="pillars,wall")
    ap.add_argument("--t-max", type=float, default=20.0, help="simulated seconds per rollout")
    ap.add_argument("--devices", type=int, default=2, help="host devices (cores) to shard over")
    ap.add_argument("--no-reference", action="store_true", help="skip the exhaustive run")
    ap.add_argument("--study-runs", type=int, default=768,
                    help="runs of the CLI study (chunks of 256; 0: skip it)")  # fmt: skip
    ap.add_argument("--only-study", action="store_true", help="measure the CLI study alone")
    ap.add_argument("--xla-default", action="store_true",
                    help="without BATCH_IDENTITY_FLAGS (XLA's default CPU code)")  # fmt: skip
    ap.add_argument("--repeats", type=int, default=3,
                    help="timed calls per pipeline and stage measurement (the least)")  # fmt: skip
    ap.add_argument("--json", default=None, metavar="FILE")
    args = ap.parse_args()
    if args.repeats < 1:
        ap.error(f"--repeats {args.repeats}: must be an integer in [1, inf)")
    return args


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None and ARGS.xla_default:  # the device count (and XLA_FLAGS' own flags) only
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={ARGS.devices}"
    )
elif ARGS is not None:  # the goflock command's XLA flags: the device count, batch identity
    import goflock_jax

    goflock_jax.use_all_cores(ARGS.devices)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

from goflock_jax import (  # noqa: E402
    geometry,
    grid_astar,
    parallel,
    perception,
    registry,
    scenarios,
    sim,
    world,
)
from goflock_jax.dynamics import point_mass_step  # noqa: E402
from goflock_jax.params import Config, make_config, make_params, with_settings  # noqa: E402
from goflock_jax.physics import PHYSICS_DEFAULTS as PHYSICS  # noqa: E402

N_AGENTS = 9


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _timed(fn, *args):
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t


def _best(fn, *args):
    """(output, seconds): the least of ``--repeats`` timed calls (on a machine whose timings
    vary from run to run, the least disturbed one)."""
    best = float("inf")
    for _ in range(ARGS.repeats):
        out, seconds = _timed(fn, *args)
        best = min(best, seconds)
    return out, best


def config(scenario: str, t_max: float) -> Config:
    return make_config(grid_shape=scenarios.SCENARIO_GRID[scenario], t_max=t_max)


def pipeline_rate(scenario: str, batch: int, t_max: float, devices: int) -> dict:
    """Drone-s per wall-s of the chunk runner on ``batch`` scenarios (seeds 0..batch-1)."""
    cfg = config(scenario, t_max)
    params = make_params()
    n_dev = min(devices, batch)
    padded = parallel.padded_chunk(batch, n_dev)
    worlds = scenarios.scenario_batch(scenario, [i % batch for i in range(padded)])
    keys = jax.random.split(jax.random.key(0), padded)
    parallel._compiled_chunk_runner.cache_clear()
    run = parallel.chunk_runner(cfg, n_dev)
    (_, traj), first = _timed(run, params, worlds, keys)
    (_, traj), wall = _best(run, params, worlds, keys)
    drone_s = float(np.asarray(traj.active)[:batch].sum()) * cfg.dt * N_AGENTS
    return {
        "batch": batch, "devices": n_dev, "drone_seconds": drone_s, "wall_s": wall,
        "drone_seconds_per_second": drone_s / wall, "compile_s": max(first - wall, 0.0),
    }  # fmt: skip


def stage_shares(scenario: str, batch: int, t_max: float) -> dict:
    """Seconds per call of each stage, vmapped over ``batch`` scenarios on one device."""
    cfg = config(scenario, t_max)
    params = make_params()
    worlds = world.fit_capacity(scenarios.scenario_batch(scenario, range(batch)), drop_unused=True)
    keys = jax.random.split(jax.random.key(0), batch)
    build = jax.jit(jax.vmap(lambda w: perception.build_known_map(params, cfg, w)))
    known, _ = _timed(build, worlds)
    _, t_build = _best(build, worlds)
    warm = dataclass_replace(cfg, t_max=2.0)
    traj = jax.jit(jax.vmap(lambda w, k, s: sim.rollout(params, warm, w, k, s)))(
        worlds, keys, known
    )
    pos, vel = traj.pos[:, -1], traj.vel[:, -1]
    update = jax.jit(jax.vmap(lambda w, s, p: perception.flock_percepts(cfg, w, s, p)))
    percepts, _ = _timed(update, worlds, known, pos)
    _, t_update = _best(update, worlds, known, pos)
    # the update's two parts: w1 (path descent + line of sight) and the exact geometry (w2, w3/w4)
    w1_only = jax.jit(jax.vmap(lambda w, s, p: jax.vmap(lambda q: _w1(cfg, w, s, q))(p)))
    _timed(w1_only, worlds, known, pos)
    _, t_w1 = _best(w1_only, worlds, known, pos)

    def ticks(w, p, v, pc):
        def tick(c, _):
            p, v = c
            cmd = registry.flock_velocities(
                params, cfg.controller, cfg.n_neighbours, p, v, pc, w.goal, cfg=cfg
            )
            p, v = point_mass_step(
                p, v, cmd, cfg.dt, PHYSICS["vel_time_constant"], PHYSICS["max_accel"]
            )
            d = sim.min_pairwise_distance(p) + sim.min_obstacle_distance(w, p)
            return (p, v), d

        return jax.lax.scan(tick, (p, v), None, length=cfg.perception_period)

    period = jax.jit(jax.vmap(ticks))
    _timed(period, worlds, pos, vel, percepts)
    _, t_ticks = _best(period, worlds, pos, vel, percepts)
    periods = cfg.n_ticks / cfg.perception_period
    per_period = {"build": t_build / periods, "perception": t_update, "ticks": t_ticks}
    total = sum(per_period.values())
    return {
        "batch": batch,
        "seconds_per_call": {
            "build": t_build,
            "perception_update": t_update,
            "ticks_of_one_period": t_ticks,
        },  # fmt: skip
        "share": {k: v / total for k, v in per_period.items()},
        "us_per_drone_update": {
            "perception_update": t_update / (batch * N_AGENTS) * 1e6,
            "w1": t_w1 / (batch * N_AGENTS) * 1e6,
            "tick": t_ticks / (batch * N_AGENTS * cfg.perception_period) * 1e6,
            "build_per_scenario_ms": t_build / batch * 1e3,
        },
    }


def _w1(cfg, w, known, p):
    """w1 of one drone at p (the part of `perception.known_percept` before the geometry)."""
    cell = cfg.planner.grid_cell
    plan = grid_astar.select_w1(
        known.free, known.dist, grid_astar.world_to_cell(p, known.origin, cell),
        grid_astar.world_to_cell(w.goal, known.origin, cell), cfg.planner.path_steps,
        grid_astar.los_samples(cfg.planner.grid_shape), kernels=cfg.kernels,
        clearance=known.clearance, steps=known.steps,
    )  # fmt: skip
    return plan.w1_cell


def loop_forms(scenario: str, batch: int, t_max: float) -> dict:
    """Seconds per call of the batch's rollouts on one device in three loop forms (the same
    trajectories): `sim.rollout` vmapped (the studies' form: a while loop over periods whose
    batched condition selects the carry and a block's records every period, the full record
    buffers once a block), `sim.rollout_scan`
    vmapped (every period, records stacked by the scan, no select) and `sim.rollout` under
    ``lax.map`` (scenarios one after another, nothing batched)."""
    cfg = config(scenario, t_max)
    params = make_params()
    worlds = world.fit_capacity(scenarios.scenario_batch(scenario, range(batch)), drop_unused=True)
    keys = jax.random.split(jax.random.key(0), batch)
    forms = {
        "while_vmap": jax.vmap(lambda w, k: sim.rollout(params, cfg, w, k)),
        "scan_vmap": jax.vmap(lambda w, k: sim.rollout_scan(params, cfg, w, k)),
        "while_map": lambda ws, ks: jax.lax.map(lambda x: sim.rollout(params, cfg, *x), (ws, ks)),
    }
    out = {"batch": batch, "seconds_per_call": {}}
    for name, fn in forms.items():
        fn = jax.jit(fn)
        _timed(fn, worlds, keys)
        out["seconds_per_call"][name] = min(_timed(fn, worlds, keys)[1] for _ in range(2))
    return out


def dataclass_replace(cfg, **kw):
    return with_settings(cfg, **kw)


def study_rate(runs: int, chunk: int = 256) -> dict:
    """Drone-s per wall-s of ``goflock run --scenario pillars`` after its first chunk."""
    from goflock_jax import cli, experiment

    with tempfile.TemporaryDirectory() as out:
        cli.main(["run", "--scenario", "pillars", "--runs", str(runs), "--chunk", str(chunk),
                  "--out", out, "--quiet"])  # fmt: skip
        with open(Path(out) / "summary.json") as f:
            timing = json.load(f)["timing_s"]["goflock"]
        duration = experiment.read_runs(Path(out) / "runs.csv")["duration"]
    later = timing["total"] - timing["first_chunk"]
    drone_s = float(N_AGENTS * np.sum(duration[chunk:]))
    # a group of scenarios flies until its last one ends: the share of its ticks that fly
    groups = duration[: len(duration) // sim.CPU_KNOWN_GROUP * sim.CPU_KNOWN_GROUP]
    groups = groups.reshape(-1, sim.CPU_KNOWN_GROUP)
    return {
        "group_occupancy": float(groups.mean() / groups.max(axis=1).mean()),
        "runs": runs, "chunk": chunk, "chunks": timing["chunks"],
        "first_chunk_s": timing["first_chunk"], "later_chunks_s": later,
        "later_drone_seconds": drone_s, "mean_flight_s": float(np.mean(duration)),
        "drone_seconds_per_second": drone_s / later,
    }  # fmt: skip


def floor_rate(
    scenario: str, batch: int, devices: int, n_ticks: int = 300, rounds: int = 3,
    kernels: str = "auto",
) -> dict:  # fmt: skip
    """Drone-steps per second of the APF + point-mass tick alone, with a fixed Percept (the
    best of ``rounds`` timed calls: on a shared machine the least disturbed one); ``kernels``
    the Config's (the neighbour selection native or in XLA)."""
    cfg = with_settings(config(scenario, 20.0), kernels=kernels)
    params = make_params()
    worlds = scenarios.scenario_batch(scenario, range(batch))
    known = jax.jit(jax.vmap(lambda w: perception.build_known_map(params, cfg, w)))(worlds)
    pos0 = worlds.starts
    percepts = jax.jit(jax.vmap(lambda w, s, p: perception.flock_percepts(cfg, w, s, p)))(
        worlds, known, pos0
    )

    def run_local(pos, goal, pc):
        def one(p, g, pc):
            def tick(c, _):
                p, v = c
                cmd = registry.flock_velocities(
                    params, cfg.controller, cfg.n_neighbours, p, v, pc, g, cfg=cfg
                )
                return point_mass_step(
                    p, v, cmd, cfg.dt, PHYSICS["vel_time_constant"], PHYSICS["max_accel"]
                ), None

            (p, v), _ = jax.lax.scan(tick, (p, jnp.zeros_like(p)), None, length=n_ticks)
            return p

        return jax.vmap(one)(pos, goal, pc)

    mesh = Mesh(np.array(jax.local_devices()[:devices]), ("s",))
    fn = jax.jit(
        jax.shard_map(run_local, mesh=mesh, in_specs=P("s"), out_specs=P("s"), check_vma=False)
    )
    _timed(fn, pos0, worlds.goal, percepts)
    wall = min(_timed(fn, pos0, worlds.goal, percepts)[1] for _ in range(rounds))
    steps = batch * N_AGENTS * n_ticks
    return {"batch": batch, "devices": devices, "drone_steps_per_second": steps / wall}


def main():
    a = ARGS
    out = {
        "cpu": cpu_model(), "cores": os.cpu_count(), "load_before": os.getloadavg(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "jax": jax.__version__, "backend": jax.default_backend(), "devices": a.devices,
        "t_max": a.t_max, "n_agents": N_AGENTS, "repeats": a.repeats,
        "pipeline": {}, "reference": {},
    }  # fmt: skip
    if a.study_runs:
        out["study"] = study_rate(a.study_runs)
        print(f"CLI study: {out['study']['drone_seconds_per_second']:.0f} drone-s/s after the "
              "first chunk", flush=True)  # fmt: skip
    if a.only_study:
        return _write(out, a.json)
    batches = [int(b) for b in a.batches.split(",")]
    for scenario in a.scenarios.split(","):
        rows = []
        for b in batches:
            r = pipeline_rate(scenario, b, a.t_max, a.devices)
            rows.append(r)
            print(f"{scenario} batch {b}: {r['drone_seconds_per_second']:.0f} drone-s/s "
                  f"(compile {r['compile_s']:.1f} s)", flush=True)  # fmt: skip
        out["pipeline"][scenario] = rows
        if not a.no_reference:
            geometry.FLAT_PRIMITIVES = False
            try:
                ref = pipeline_rate(scenario, batches[-1], a.t_max, a.devices)
            finally:
                geometry.FLAT_PRIMITIVES = True
            speedup = rows[-1]["drone_seconds_per_second"] / ref["drone_seconds_per_second"]
            ref["speedup_of_flat_primitives"] = speedup
            out["reference"][scenario] = ref
            print(f"{scenario} batch {batches[-1]} reference formulas: "
                  f"{ref['drone_seconds_per_second']:.0f} drone-s/s "
                  f"(component-wise: {speedup:.2f}x)", flush=True)  # fmt: skip
    out["stages"] = {s: stage_shares(s, 64, a.t_max) for s in a.scenarios.split(",")}
    print("stages", json.dumps(out["stages"], indent=1), flush=True)
    out["loop_forms"] = {"pillars": loop_forms("pillars", 32, a.t_max)}
    print("loop forms", json.dumps(out["loop_forms"], indent=1), flush=True)
    out["floor"] = floor_rate("pillars", 256, a.devices)
    xla = floor_rate("pillars", 256, a.devices, kernels="xla")["drone_steps_per_second"]
    out["floor"]["xla_neighbours_drone_steps_per_second"] = xla
    print(f"floor: {out['floor']['drone_steps_per_second'] / 1e6:.2f} M drone-steps/s "
          f"(neighbours in XLA: {xla / 1e6:.2f} M)", flush=True)  # fmt: skip
    best = out["pipeline"].get("pillars", [{}])[-1]
    out["drone_seconds_per_second"] = best.get("drone_seconds_per_second")
    out["floor_drone_seconds_per_second"] = out["floor"]["drone_steps_per_second"] / Config().nav_hz
    return _write(out, a.json)


def _write(out: dict, path: str | None) -> None:
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["load_after"] = os.getloadavg()
    if path:
        with open(path, "w") as f:
            json.dump(out, f, indent=1)
            f.write("\n")


if __name__ == "__main__":
    main()
