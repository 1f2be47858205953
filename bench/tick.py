"""Benchmark the navigation tick (issue 14, the floor): APF + point mass with a given Percept, and
what the rest of the tick adds.

    python bench/tick.py [--batch 256] [--devices 2] [--json FILE]

Reports, on 9-drone pillar scenarios with the Percepts of their start positions:

* the floor (`known.floor_rate`: APF + point mass alone, drone-steps per second, the batch
  sharded over ``--devices`` host devices), and in the same run the same floor with the
  neighbour selection in XLA (``kernels = "xla"``: `apf.flock_neighbours`' argmin rounds)
  instead of the native kernel, the two alternated twice, and the ratio of the best of each;
* nanoseconds per drone-tick of the tick as `sim._period` runs it (one device, a quarter of the
  batch, 60 ticks): the law and the dynamics with the zero-std noise draws skipped
  (``noise_draws`` resolved) and made (every draw at std 0, as before), then adding the
  per-tick distances (`sim.min_pairwise_distance`, `sim._obstacle_clearance`) and kinematic
  contact (`contact.surface` + `contact.project`);
* the CPU model and the load average before and after (the machine may be shared: compare only
  numbers of one run).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _parse():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--devices", type=int, default=2, help="host devices (cores) to shard over")
    ap.add_argument("--rounds", type=int, default=5, help="timed calls per variant (the best)")
    ap.add_argument("--json", default=None, metavar="FILE")
    return ap.parse_args()


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None:  # the goflock command's XLA flags: the device count, batch identity
    import goflock_jax

    goflock_jax.use_all_cores(ARGS.devices)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import known  # noqa: E402

from goflock_jax import contact, perception, registry, scenarios, sim, world  # noqa: E402
from goflock_jax.dynamics import make_dynamics  # noqa: E402
from goflock_jax.params import make_params, with_settings  # noqa: E402
from goflock_jax.physics import default_physics  # noqa: E402
from goflock_jax.types import replace  # noqa: E402


def floor_with_reference(batch: int, devices: int, sittings: int = 2) -> dict:
    """The floor with the native neighbour selection and with XLA's, alternated ``sittings``
    times (the best of each: the machine's speed drifts between calls)."""
    rates = {"auto": [], "xla": []}
    for _ in range(sittings):
        for kernels, got in rates.items():
            got.append(known.floor_rate("pillars", batch, devices, kernels=kernels))
    out = max(rates["auto"], key=lambda r: r["drone_steps_per_second"])
    ref = max(r["drone_steps_per_second"] for r in rates["xla"])
    out["sittings"] = {k: [r["drone_steps_per_second"] for r in v] for k, v in rates.items()}
    out["xla_neighbours_drone_steps_per_second"] = ref
    out["speedup"] = out["drone_steps_per_second"] / ref
    return out


def tick_costs(batch: int, rounds: int, n_ticks: int = 60) -> dict:
    """ns per drone-tick of the tick's parts (one device), best of ``rounds`` interleaved calls."""
    cfg = known.config("pillars", 20.0)
    params, physics = make_params(), default_physics()
    worlds = world.fit_capacity(scenarios.scenario_batch("pillars", range(batch)))
    known_maps = jax.jit(jax.vmap(lambda w: perception.build_known_map(params, cfg, w)))(worlds)
    percepts = jax.jit(jax.vmap(lambda w, s, p: perception.flock_percepts(cfg, w, s, p)))(
        worlds, known_maps, worlds.starts
    )
    keys = jax.random.split(jax.random.key(0), batch)

    def program(cfg, parts):
        def one(w, pc, key):
            dyn = make_dynamics(cfg, w, physics)
            body = dyn.init(w.starts.astype(jnp.float32), key)
            surf = contact.surface(w, body.pos) if "contact" in parts else None

            def tick(c, t):
                body, surf = c
                error = jnp.zeros_like(body.pos)
                pos, vel, _, k_vel, _ = sim.flock_view(cfg, physics, key, 0, t, body, None, error)
                cmd = registry.flock_velocities(
                    params, cfg.controller, cfg.n_neighbours, pos, vel, pc, w.goal, cfg=cfg,
                    physics=physics,
                )  # fmt: skip
                body = dyn.step(body, cmd, k_vel)
                if "contact" in parts:
                    p, v = contact.project(surf, body.pos, body.vel, physics.drone_radius)
                    body = replace(body, pos=p, vel=v)
                out = body.pos[0, 0]
                if "pair" in parts:
                    out = out + sim.min_pairwise_distance(body.pos)
                if "obstacle" in parts:
                    clearance, new_surf = sim._obstacle_clearance(cfg, w, body.pos)
                    out, surf = out + clearance, surf if new_surf is None else new_surf
                return (body, surf), out

            return jax.lax.scan(tick, (body, surf), jnp.arange(n_ticks))[1]

        return jax.jit(jax.vmap(one))

    skip = with_settings(cfg, noise_draws="none")
    variants = {
        "law_dynamics": program(skip, ()),
        "law_dynamics_every_draw": program(with_settings(cfg, noise_draws="pos+vel+gust"), ()),
        "plus_min_pairwise": program(skip, ("pair",)),
        "plus_obstacle_distance": program(skip, ("pair", "obstacle")),
        "plus_contact": program(
            with_settings(skip, collision_response="contact"), ("pair", "obstacle", "contact")
        ),
    }
    best = {}
    for name, fn in variants.items():
        jax.block_until_ready(fn(worlds, percepts, keys))
        best[name] = float("inf")
    for _ in range(rounds):
        for name, fn in variants.items():
            t = time.perf_counter()
            jax.block_until_ready(fn(worlds, percepts, keys))
            best[name] = min(best[name], time.perf_counter() - t)
    ns = {k: v / (batch * known.N_AGENTS * n_ticks) * 1e9 for k, v in best.items()}
    return {"batch": batch, "ticks": n_ticks, "ns_per_drone_tick": ns}


def main():
    a = ARGS
    out = {
        "cpu": known.cpu_model(), "cores": os.cpu_count(), "load_before": os.getloadavg(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "jax": jax.__version__, "backend": jax.default_backend(), "devices": a.devices,
        "n_agents": known.N_AGENTS,
    }  # fmt: skip
    out["floor"] = floor_with_reference(a.batch, a.devices)
    f = out["floor"]
    rate, ref = f["drone_steps_per_second"] / 1e6, f["xla_neighbours_drone_steps_per_second"] / 1e6
    print(f"floor: {rate:.2f} M drone-steps/s (neighbours in XLA {ref:.2f} M: "
          f"{f['speedup']:.2f}x)", flush=True)  # fmt: skip
    out["tick"] = tick_costs(max(a.batch // 4, 1), a.rounds)
    for name, ns in out["tick"]["ns_per_drone_tick"].items():
        print(f"{name:26s} {ns:7.0f} ns per drone-tick", flush=True)
    out["load_after"] = os.getloadavg()
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
            fh.write("\n")


if __name__ == "__main__":
    main()
