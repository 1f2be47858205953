"""How low the drones fly in worlds without a ground (pillars, wall): each run's lowest drone.

    python scripts/min_altitude.py [--scenario pillars] [--perception known] [--runs 64]
        [--controllers goflock,baseline] [--t-max 60] [--json FILE]

Flies seeds 0..runs-1 (`sim.batch_rollout`, key 1, collision_response = contact, the paper's
gains) and reports per controller the median of each run's lowest altitude over its active
ticks, how many runs had a drone below the collision radius (0.3 m) and below z = 0, and the
lowest and highest altitudes.
"""

import argparse
import json

import goflock_jax

goflock_jax.use_all_cores()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from goflock_jax import scenarios, sim  # noqa: E402
from goflock_jax.params import make_config, make_params  # noqa: E402


def altitudes(scenario: str, perception: str, controller: str, runs: int, t_max: float) -> dict:
    cfg = make_config(
        grid_shape=scenarios.SCENARIO_GRID[scenario], t_max=t_max, perception=perception,
        controller=controller, collision_response="contact",
    )  # fmt: skip
    worlds = scenarios.scenario_batch(scenario, range(runs))
    traj = sim.batch_rollout(make_params(), cfg, worlds, jax.random.split(jax.random.key(1), runs))
    active = np.asarray(traj.active)[:, :, None]
    z = np.asarray(traj.pos)[..., 2]
    lowest = np.where(active, z, np.inf).min(axis=(1, 2))
    highest = np.where(active, z, -np.inf).max(axis=(1, 2))
    return {
        "runs": runs, "median_lowest_m": float(np.median(lowest)),
        "runs_below_collision_radius": int(np.sum(lowest < cfg.collision_radius)),
        "runs_below_0": int(np.sum(lowest < 0.0)), "lowest_m": float(lowest.min()),
        "highest_m": float(highest.max()),
    }  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="pillars", choices=["pillars", "wall", "pillar"])
    ap.add_argument("--perception", default="known", choices=["known", "depth"])
    ap.add_argument("--runs", type=int, default=64)
    ap.add_argument("--controllers", default="goflock,baseline")
    ap.add_argument("--t-max", type=float, default=60.0)
    ap.add_argument("--json", default=None, metavar="FILE")
    a = ap.parse_args()
    if a.runs < 1:
        ap.error(f"--runs {a.runs}: must be an integer in [1, inf)")
    out = {"scenario": a.scenario, "perception": a.perception, "t_max": a.t_max}
    for c in a.controllers.split(","):
        out[c] = altitudes(a.scenario, a.perception, c, a.runs, a.t_max)
        print(c, out[c], flush=True)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
            fh.write("\n")


if __name__ == "__main__":
    main()
