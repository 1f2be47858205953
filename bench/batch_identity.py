"""Does a batch equal its scenarios run one at a time? Known-map pillar flights, per loop form.

    python bench/batch_identity.py [--batch 32] [--t-max 12]

Runs ``sim.batch_rollout`` of BATCH pillar scenarios (seeds 0..BATCH-1, key 7) under each
``Config.scenario_loop`` form (vmap, groups), then each scenario alone with ``sim.rollout``, and
prints per form how many scenarios differ from their single run and by how much (largest
|Δpos| in m and |Δmin_interagent|). A difference is XLA's CPU code rounding the same
arithmetic differently at another batch width (vectorised FMA contraction and reduction
order); the project's standard is that there is none.
"""

import argparse

import jax
import numpy as np

from goflock_jax import scenarios, sim
from goflock_jax.params import make_config, make_params, with_settings


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--t-max", type=float, default=12.0)
    args = ap.parse_args()
    cfg = make_config(
        {"t_max": args.t_max, "planner.grid_shape": scenarios.SCENARIO_GRID["pillars"]}
    )
    worlds = scenarios.scenario_batch("pillars", list(range(args.batch)))
    keys = jax.random.split(jax.random.PRNGKey(7), args.batch)
    alone = jax.jit(sim.rollout, static_argnums=1)
    singles = [
        alone(make_params(), cfg, jax.tree_util.tree_map(lambda x, i=i: x[i], worlds), keys[i])
        for i in range(args.batch)
    ]
    for loop in ("vmap", "groups"):
        batch = sim.batch_rollout(
            make_params(), with_settings(cfg, scenario_loop=loop), worlds, keys
        )
        differ = []
        for i, one in enumerate(singles):
            d_pos = np.abs(np.asarray(one.pos) - np.asarray(batch.pos[i])).max()
            d_min = np.abs(np.asarray(one.min_interagent) - np.asarray(batch.min_interagent[i]))
            if d_pos > 0 or d_min.max() > 0:
                differ.append((i, float(d_pos), float(d_min.max())))
        worst = max((d for _, d, _ in differ), default=0.0)
        print(f"{loop}: {len(differ)} of {args.batch} scenarios differ from their single run; "
              f"largest |Δpos| {worst:.3g} m; first: {differ[:4]}", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
