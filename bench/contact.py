"""Per-tick cost of collision_response = "contact" on the known map (point mass).

    python bench/contact.py                  # pillars, batch 32, 10 s flights, best of 5
    python bench/contact.py --worlds 8 --t-max 5 --repeats 3

Two timings per response, both batch-vmapped over ``--worlds`` pillar scenarios (9 drones):
- geometry: the per-tick obstacle work alone, jitted (`sim.min_obstacle_distance` for
  pass/stop; `contact.surface` + `contact.project` for contact);
- flight: `sim.batch_rollout` of the whole flight (APF, perception, dynamics, metrics), with
  the Baseline without eq. 5 (it pushes into the pillars); per tick = time / ticks.
Timings alternate between the responses, so machine load hits both alike; the ratio is the
figure to quote.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

from goflock_jax import contact, geometry, scenarios, sim
from goflock_jax.params import make_config, make_params, with_settings


def _best(fn, args, repeats):
    jax.block_until_ready(fn(*args))  # compile
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=32)
    ap.add_argument("--t-max", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)
    worlds = scenarios.scenario_batch("pillars", range(a.worlds))
    keys = jax.random.split(jax.random.PRNGKey(0), a.worlds)
    base = make_config(controller="baseline", baseline_eq5=False, t_max=a.t_max,
        grid_shape=geometry.grid_shape_for_bounds(scenarios.SCENARIO_BOUNDS["pillars"]),
    )  # fmt: skip
    pos = worlds.starts + 0.01  # [B, M, 3]

    @jax.jit
    def plain(w, p):
        return jax.vmap(sim.min_obstacle_distance)(w, p)

    @jax.jit
    def touching(w, p):
        def one(w, p):
            surf = contact.surface(w, p)
            q, v = contact.project(surf, p + 0.05, jnp.ones_like(p), 0.15)
            return jnp.min(surf.sd), q, v

        return jax.vmap(one)(w, p)

    out = {"worlds": a.worlds, "drones": int(pos.shape[1]), "t_max": a.t_max}
    geometry_times = {"pass": [], "contact": []}
    flight = {"pass": [], "contact": []}
    cfgs = {r: with_settings(base, collision_response=r) for r in flight}
    params = make_params()
    for _ in range(2):  # alternate, twice
        geometry_times["pass"].append(_best(plain, (worlds, pos), a.repeats))
        geometry_times["contact"].append(_best(touching, (worlds, pos), a.repeats))
        for r, cfg in cfgs.items():
            flight[r].append(_best(sim.batch_rollout, (params, cfg, worlds, keys), a.repeats))
    ticks = cfgs["pass"].n_ticks
    for name, times in (("geometry_s", geometry_times), ("flight_s", flight)):
        out[name] = {r: min(t) for r, t in times.items()}
        out[name]["ratio"] = out[name]["contact"] / out[name]["pass"]
    out["per_tick_ms"] = {r: 1e3 * out["flight_s"][r] / ticks for r in flight}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
