"""Experiment 2 (paper, Baseline Comparisons): a field of infinitely tall obstacles (2 m
diagonal, randomly placed ~3 m apart; world.pillars), 9 drones, φmax = 2 m/s, Baseline vs
GO-Flock, paper gains. Default 200 runs per controller.

One study per perception: ``pillars-depth`` (reported) and ``pillars-known`` (reference);
flights go on after a collision (``--collision``, default contact). Study seed 1.

    python -m goflock_jax.sweeps.exp2 --out results/exp2 [--runs N] [--resume]
        [--perception depth,known] [--collision contact|pass|stop]
"""

from __future__ import annotations

import sys

from goflock_jax.sweeps import common

CONTROLLERS = common.EXPERIMENTS["exp2"]["controllers"]


def studies(args) -> dict:
    return common.experiment_studies(args, "exp2")


def main(argv=None):
    args = common.experiment_parser(__doc__, runs=200).parse_args(argv)
    return common.run_sweep("exp2", args, studies(args), argv)


if __name__ == "__main__":
    sys.exit(common.main_guard(main))
