"""Hash known-map trajectories, to check that a change keeps every result bit for bit.

    PYTHONPATH=<checkout> python bench/trajectory_hashes.py OUT.json [CASE,CASE,...]

Run once with PYTHONPATH at a checkout before the change and once after; the two JSON files
must be equal. Each case is ``sim.batch_rollout`` of a few scenarios (key 7), hashed field by
field (sha256 of the bytes, signs of zeros included): pos, vel, active, min_interagent,
min_obstacle, w1.
"""

import hashlib
import json
import sys

import jax
import numpy as np

import goflock_jax
from goflock_jax import scenarios, sim
from goflock_jax.params import make_config, make_params
from goflock_jax.physics import make_physics

FIELDS = ("pos", "vel", "active", "min_interagent", "min_obstacle", "w1")
# name: (Config settings, scenario, batch, Physics overrides)
CASES = {
    "pillars16": (dict(t_max=12.0), "pillars", 16, {}),
    "wall4": (dict(t_max=8.0), "wall", 4, {}),
    "noisy_radio4": (dict(t_max=6.0), "pillars", 4,
                     dict(pos_noise_std=0.1, vel_noise_std=0.2, gust_std=0.3, comm_hz=10.0)),
    "gust_only4": (dict(t_max=6.0), "pillars", 4, dict(gust_std=0.3, wind_speed=1.0)),
    "mcguire4": (dict(t_max=6.0, controller="mcguire"), "pillars", 4, dict(vel_noise_std=0.1)),
    "contact4": (dict(t_max=6.0, collision_response="contact"), "pillars", 4, {}),
    # flights that end before t_max: the records of the periods after the end
    "ended8": (dict(t_max=40.0), "pillars", 8, {}),
    "ended4_map": (dict(t_max=40.0, scenario_loop="map"), "pillars", 4, {}),
}  # fmt: skip


def hashes(traj) -> dict:
    """The first 16 hex digits of each field's sha256."""

    def digest(x):
        return hashlib.sha256(np.ascontiguousarray(np.asarray(x)).tobytes()).hexdigest()[:16]

    return {f: digest(getattr(traj, f)) for f in FIELDS}


def main():
    out_path = sys.argv[1]
    names = sys.argv[2].split(",") if len(sys.argv) > 2 else list(CASES)
    print("package:", goflock_jax.__file__, flush=True)
    out = {}
    for name in names:
        settings, scenario, batch, physics = CASES[name]
        cfg = make_config(grid_shape=scenarios.SCENARIO_GRID[scenario], **settings)
        worlds = scenarios.scenario_batch(scenario, range(batch))
        keys = jax.random.split(jax.random.key(7), batch)
        physics = make_physics(**physics) if physics else None  # None: the defaults
        out[name] = hashes(sim.batch_rollout(make_params(), cfg, worlds, keys, physics=physics))
        print(name, out[name], flush=True)
    with open(out_path, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
