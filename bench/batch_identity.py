"""Does a batch equal its scenarios run one at a time? Known-map flights, per loop form.

    python bench/batch_identity.py [--batch 32] [--t-max 12] [--scenario pillars] [--noisy]
                                   [--xla-default]

Runs ``sim.batch_rollout`` of BATCH scenarios (seeds 0..BATCH-1, key 7) under each
``Config.scenario_loop`` form (vmap, groups), then each scenario alone with ``sim.rollout``, on
the generator's world and on the world trimmed to the batch's slots in use as
``batch_rollout`` trims it (`world.fit_capacity`), and prints per form and reference how many
scenarios differ from their single run in any field of the Trajectory, and by how much
(largest |Δpos| in m and |Δmin_interagent|). ``--noisy``: pose and
velocity noise (std 0.2 m, 0.1 m/s).

The process asks for XLA's flags as the ``goflock`` command does (`goflock_jax.use_all_cores`,
which sets `goflock_jax.BATCH_IDENTITY_FLAGS`). With ``--xla-default`` (XLA's own code
generation) scenarios differ by ulps that grow over the flight: XLA's LLVM backend fuses a
product with the add after it into an FMA in some loop layouts and not in others (the loop
vectorizer reads f32[..., 3] rows as interleaved groups at batch widths of 4 and more, whose
shuffles keep the product apart), and large fusions (the batch's pairwise distances at width
32) go to the YNNPACK library. Measured (docs/known.md, "Batch identity"): without the flags
all 32 pillar scenarios (12 s) differ under vmap and 31 under groups, by up to 6e-5 m; with
them (x86-64: no FMA in XLA's code, no YNNPACK fusions) none differ, on the generator's and on
the trimmed world, also with ``--noisy --t-max 6``, and on the wall (``--scenario wall
--batch 16 --t-max 8``).
"""

import argparse

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--batch", type=int, default=32)
ap.add_argument("--t-max", type=float, default=12.0)
ap.add_argument("--scenario", default="pillars")
ap.add_argument("--noisy", action="store_true", help="pose and velocity noise")
ap.add_argument("--xla-default", action="store_true", help="without BATCH_IDENTITY_FLAGS")
ARGS = ap.parse_args() if __name__ == "__main__" else None

import goflock_jax  # noqa: E402

if ARGS is not None and not ARGS.xla_default:
    goflock_jax.use_all_cores()  # before JAX runs anything

import jax  # noqa: E402
import numpy as np  # noqa: E402

from goflock_jax import scenarios, sim  # noqa: E402
from goflock_jax import world as world_lib  # noqa: E402
from goflock_jax.params import make_config, make_params, with_settings  # noqa: E402
from goflock_jax.physics import default_physics, make_physics  # noqa: E402

leaves = jax.tree_util.tree_leaves


def main(args) -> int:
    cfg = make_config(
        {"t_max": args.t_max, "planner.grid_shape": scenarios.SCENARIO_GRID[args.scenario]}
    )
    physics = make_physics(pos_noise_std=0.2, vel_noise_std=0.1) if args.noisy else None
    physics = default_physics() if physics is None else physics
    worlds = scenarios.scenario_batch(args.scenario, list(range(args.batch)))
    keys = jax.random.split(jax.random.PRNGKey(7), args.batch)
    alone = jax.jit(sim.rollout, static_argnums=1)

    def singles_of(ws):
        return [
            alone(make_params(), cfg, world_lib.world_at(ws, i), keys[i], physics=physics)
            for i in range(args.batch)
        ]

    references = {  # each scenario alone on the generator's capacities, and trimmed as a batch
        "generator's capacities": singles_of(worlds),
        "trimmed": singles_of(world_lib.fit_capacity(worlds)),
    }
    print(f"{args.scenario}, batch {args.batch}, {args.t_max} s, noisy {args.noisy}, "
          f"XLA flags {'default' if args.xla_default else 'BATCH_IDENTITY_FLAGS'}")  # fmt: skip
    for loop in ("vmap", "groups"):
        batch = sim.batch_rollout(
            make_params(), with_settings(cfg, scenario_loop=loop), worlds, keys, physics=physics
        )
        for name, singles in references.items():
            differ = []
            for i, one in enumerate(singles):
                d_pos = np.abs(np.asarray(one.pos) - np.asarray(batch.pos[i])).max()
                d_min = np.abs(np.asarray(one.min_interagent) - np.asarray(batch.min_interagent[i]))
                pairs = zip(leaves(one), leaves(batch), strict=True)
                if not all(np.array_equal(np.asarray(a), np.asarray(b[i])) for a, b in pairs):
                    differ.append((i, float(d_pos), float(d_min.max())))
            worst = max((d for _, d, _ in differ), default=0.0)
            print(
                f"{loop}: {len(differ)} of {args.batch} scenarios differ from their single run "
                f"({name}); largest |Δpos| {worst:.3g} m; first: {differ[:4]}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(ARGS))
