"""Experiment 1 (paper, Baseline Comparisons): one infinitely tall 5 m x 0.5 m wall, 9 drones,
varied start and end points (world.wall), McGuire-style siphoning vs GO-Flock, paper gains
(φmax = 2 m/s). Default 200 runs per controller; the figure has one panel column per method.

One study per perception: ``wall-depth`` (the reported rows: each drone's depth map) and
``wall-known`` (the known map, the perfect-perception reference); flights go on after a
collision (``--collision``, default contact). Evaluated on study seed 1 (the McGuire gain was
tuned on seed 0, see controllers.py).

    python -m goflock_jax.sweeps.exp1 --out results/exp1 [--runs N] [--resume]
        [--perception depth,known] [--collision contact|pass|stop]
"""

from __future__ import annotations

import sys

from goflock_jax.sweeps import common

CONTROLLERS = common.EXPERIMENTS["exp1"]["controllers"]


def studies(args) -> dict:
    return common.experiment_studies(args, "exp1")


def main(argv=None):
    args = common.experiment_parser(__doc__, runs=200).parse_args(argv)
    return common.run_sweep("exp1", args, studies(args), argv)


if __name__ == "__main__":
    sys.exit(common.main_guard(main))
