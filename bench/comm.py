"""Benchmark the communication model's cost on the default known-map pipeline.

    python bench/comm.py [--batch 32] [--t-max 10] [--repeats 3] [--no-rollout] [--json FILE]

In one run, on the pillars (9 drones, point mass, known map, 5 Hz perception, 30 Hz ticks),
one device, three programs: the ideal link (``Config.comm_model = "ideal"``, the shared
table), the radio at the default Physics (``"radio"``: the same flights bit for bit, the ring
buffer and per-receiver tables paid for) and the radio with the issue's example
(``comm_delay = 0.2, packet_loss = 0.3, comm_hz = 10``). For each:

* the tick alone: 60 navigation ticks (sim.flock_view, the law, the point mass, the per-tick
  distances) with the start's Percept held, jitted and vmapped over the batch:
  ``tick_us_per_drone`` (µs per drone and tick);
* one perception period (the Percept update + 6 ticks, ``sim._period``) from the start state;
* the whole rollout (``parallel.chunk_runner``; skipped with ``--no-rollout``): drone-seconds
  simulated per wall second;

each timed ``--repeats`` times, the programs interleaved, the best kept, in wall time and in
this process's CPU time (all its threads; steadier when other processes share the CPU):
compare the ratios. Prints JSON with the CPU model and the load before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax import parallel, perception, registry, scenarios, sim
from goflock_jax.dynamics import make_dynamics
from goflock_jax.params import make_config, make_params, with_settings
from goflock_jax.physics import make_physics

N_AGENTS = 9
EXAMPLE = dict(comm_delay=0.2, packet_loss=0.3, comm_hz=10.0)


def cpu_model() -> str:
    out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    lines = [ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")]
    return lines[0] if lines else "unknown"


def _timed(fn):
    """(output, wall s, process CPU s: every thread of this process)."""
    t, cpu = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t, time.process_time() - cpu


TICKS = 60  # navigation ticks per timed call of the tick stage (2 s of flight)


def _ticks(params, cfg, physics, world, key, carry):
    """TICKS navigation ticks as sim's tick runs them (flock_view, the law, the point mass,
    the per-tick distances), with the start's Percept held fixed: the tick's own cost."""
    _, percepts, _ = perception.update_perception(
        params, cfg, world, carry.perception, carry.body.pos, carry.body.vel, key, None, physics
    )
    dynamics = make_dynamics(cfg, world, physics)

    def tick(state, t):
        body, radio, error = state
        pos, vel, radio, k_vel, error = sim.flock_view(cfg, physics, key, 0, t, body, radio, error)
        v_cmd = registry.flock_velocities(
            params, cfg.controller, cfg.n_neighbours, pos, vel, percepts, world.goal, cfg=cfg,
            physics=physics,
        )  # fmt: skip
        body = dynamics.step(body, v_cmd, k_vel)
        d = sim.min_pairwise_distance(body.pos) + sim.min_obstacle_distance(world, body.pos)
        return (body, radio, error), d

    state = (carry.body, carry.comm, carry.pose_error)
    return jax.lax.scan(tick, state, jnp.arange(TICKS))[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--t-max", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-rollout", action="store_true", help="time the period stages only")
    ap.add_argument("--json", default=None, metavar="FILE")
    args = ap.parse_args()
    load_before = os.getloadavg()
    cfg = make_config(grid_shape=scenarios.SCENARIO_GRID["pillars"], t_max=args.t_max)
    params = make_params()
    worlds = scenarios.scenario_batch("pillars", range(args.batch))
    keys = jax.random.split(jax.random.key(0), args.batch)
    variants = {
        "ideal": (with_settings(cfg, comm_model="ideal"), make_physics()),
        "radio_defaults": (with_settings(cfg, comm_model="radio"), make_physics()),
        "radio_example": (with_settings(cfg, comm_model="radio"), make_physics(**EXAMPLE)),
    }
    calls = {}
    for name, (c, ph) in variants.items():
        carry = jax.jit(jax.vmap(lambda w, k, c=c, ph=ph: sim._initial_carry(
            params, c, w, k, physics=ph)))(worlds, keys)  # fmt: skip
        period = jax.jit(jax.vmap(lambda w, k, s, c=c, ph=ph: sim._period(
            params, c, w, k, 0, s, may_be_done=False, physics=ph)))  # fmt: skip
        runner = parallel.chunk_runner(c, 1)
        ticks = jax.jit(jax.vmap(lambda w, k, s, c=c, ph=ph: _ticks(params, c, ph, w, k, s)))
        calls[name] = {
            "ticks": lambda f=ticks, s=carry: f(worlds, keys, s),
            "period": lambda p=period, s=carry: p(worlds, keys, s),
            "rollout": lambda r=runner, ph=ph: r(params, worlds, keys, ph),
        }
    result = {name: {} for name in calls}
    stages = ("ticks", "period") if args.no_rollout else ("ticks", "period", "rollout")
    for stage in stages:
        best = {name: [np.inf, np.inf] for name in calls}
        for name in calls:  # compile
            _timed(calls[name][stage])
        for _ in range(args.repeats):  # interleaved, so load changes hit every program
            for name in calls:
                out, wall, cpu = _timed(calls[name][stage])
                best[name] = [min(best[name][0], wall), min(best[name][1], cpu)]
                if stage == "rollout":
                    drone_s = float(np.asarray(out[1].active).sum()) * cfg.dt * N_AGENTS
                    result[name]["rollout_drone_seconds"] = drone_s
        for name in calls:
            result[name][f"{stage}_wall_s"], result[name][f"{stage}_cpu_s"] = best[name]
    drone_ticks = args.batch * N_AGENTS * TICKS
    for name in calls:
        r = result[name]
        for clock in ("wall", "cpu"):
            r[f"tick_us_per_drone_{clock}"] = r[f"ticks_{clock}_s"] / drone_ticks * 1e6
            for stage in stages:
                key = f"{stage}_{clock}_s"
                r[f"{stage}_{clock}_ratio_to_ideal"] = r[key] / result["ideal"][key]
        if "rollout_drone_seconds" in r:
            r["rollout_drone_seconds_per_wall_second"] = (
                r["rollout_drone_seconds"] / r["rollout_wall_s"]
            )
    out = {
        "command": f"python bench/comm.py --batch {args.batch} --t-max {args.t_max} "
        f"--repeats {args.repeats}" + (" --no-rollout" if args.no_rollout else ""),
        "cpu": cpu_model(), "load_before": load_before, "load_after": os.getloadavg(),
        "batch": args.batch, "agents": N_AGENTS, "t_max": args.t_max, "results": result,
    }  # fmt: skip
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
