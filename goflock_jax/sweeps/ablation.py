"""Obstacle-avoidance ablation (paper, Section Obstacle Avoidance Ablation Study): one
infinitely tall square pillar of 2.5 m diagonal (world.pillar), 6 drones, τ = 2 m, |N| = 3,
modes 1-3 (controllers ablation-1/2/3). Default 100 runs per mode.

One study per perception: ``pillar-depth`` (reported) and ``pillar-known`` (reference). A
collision does not end the flight (``--collision``, default contact: the drones cannot enter
the pillar), so obstacle and inter-agent collisions are both counted over the whole flight and
reported separately. Whether a run collides at all does not depend on this choice (the flight
up to its first collision is the same), so the collision rate is the paper's "runs that
collide". Study seed 1.

    python -m goflock_jax.sweeps.ablation --out results/ablation [--runs N] [--resume]
        [--perception depth,known] [--collision contact|pass|stop]
"""

from __future__ import annotations

import sys

from goflock_jax.sweeps import common

CONTROLLERS = common.EXPERIMENTS["ablation"]["controllers"]


def studies(args) -> dict:
    return common.experiment_studies(args, "ablation")


def main(argv=None):
    args = common.experiment_parser(__doc__, runs=100).parse_args(argv)
    return common.run_sweep("ablation", args, studies(args), argv)


if __name__ == "__main__":
    sys.exit(common.main_guard(main))
