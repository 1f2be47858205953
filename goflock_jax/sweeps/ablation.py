"""Obstacle-avoidance ablation (paper, Section Obstacle Avoidance Ablation Study): one
infinitely tall square pillar of 2.5 m diagonal (world.pillar), 6 drones, τ = 2 m, |N| = 3,
modes 1-3 (controllers ablation-1/2/3). Default 100 runs per mode.

A collision does not end the episode here (``collision_response = "pass"``): the flight goes on
to the goal or the time limit, so obstacle and inter-agent collisions are both counted over
the whole flight and reported separately. Whether a run collides at all does not depend on
this choice (the flight up to its first collision is the same), so the collision rate is the
paper's "runs that collide".

    python -m goflock_jax.sweeps.ablation --out results/ablation [--runs N] [--resume]
"""

from __future__ import annotations

import sys

from goflock_jax.sweeps import common

CONTROLLERS = ("ablation-1", "ablation-2", "ablation-3")


def studies(args) -> dict:
    return {
        "pillar": common.make_study(
            args,
            "pillar",
            CONTROLLERS,
            n_agents=6,
            runs=args.runs,
            params={"tau": 2.0},
            config={"n_neighbours": 3, "collision_response": "pass"},
        )  # fmt: skip
    }


def main(argv=None):
    args = common.parser(__doc__, runs=100).parse_args(argv)
    return common.run_sweep("ablation", args, studies(args), argv)


if __name__ == "__main__":
    sys.exit(common.main_guard(main))
