"""Which of the paper's unstated choices its conclusions depend on: Experiments 1, 2 and the
ablation with the reported defaults, then one reading changed at a time.

    python -m goflock_jax.sweeps.readings --out DIR [--runs N] [--resume]
        [--readings NAME[,NAME...]] [--experiments exp2,ablation,exp1]

Each cell is a study in DIR/<reading>/<experiment>/ (runs.csv, summary.json, ...). The
defaults: eq. 5 gated on |p_{i-w2}| < σs over both sides, eq. 1's norm clamp, β = 0.3 m, a
planar start, collision_response = contact, depth perception (common.REPORTED_*). The
readings (`READINGS`), in the order they run:

    default                      the defaults
    collision_response-pass      the flight goes on, drones pass through obstacles
    eq5_gate-either              eq. 5 while min(|p_{w4-w3}|, |p_{i-w2}|) < σs
    eq5_sides-obstacle-ward      eq. 5 removes only the part of v_ij toward the obstacle
    collision_response-stop      a collision ends the flight
    eq1_scaling-axis             eq. 1's per-axis clip instead of the norm clamp
    beta-0.1, beta-0.6           eq. 2's dead band β
    start_formation-cluster3d    a 3D start cluster (world.bcc_offsets)
    perception-known             the known map

``default`` and ``perception-known`` are exactly the main sweeps' depth and known-map studies
(same seed, same settings; `SAME_AS_MAIN`): after those ran, skip them with ``--readings`` and
the report reads the main sweeps' cells instead. ``--resume --runs N`` extends a finished
sweep to N runs per cell (run r does not depend on the total).

Experiments run in the order exp2, ablation, exp1 within each reading; every study is seeded
as the main sweeps (study seed 1), so a reading differs from the default only by its change.
"""

from __future__ import annotations

import sys

from goflock_jax.sweeps import common

EXPERIMENT_ORDER = ("exp2", "ablation", "exp1")


# reading name -> {"params": {...}, "config": {...}} changed from the defaults (a function of
# nothing but the name, so --resume finds the same studies)
READINGS = {
    "default": {},
    "collision_response-pass": {"collision": "pass"},
    "eq5_gate-either": {"config": {"eq5_gate": "either"}},
    "eq5_sides-obstacle-ward": {"config": {"eq5_sides": "obstacle-ward"}},
    "collision_response-stop": {"collision": "stop"},
    "eq1_scaling-axis": {"config": {"eq1_scaling": "axis"}},
    "beta-0.1": {"params": {"beta": 0.1}},
    "beta-0.6": {"params": {"beta": 0.6}},
    "start_formation-cluster3d": {"config": {"start_formation": "cluster3d"}},
    "perception-known": {"config": {"perception": common.REFERENCE_PERCEPTION}},
}
# Readings whose studies are exactly the main sweeps' (exp1/exp2/ablation, same seed and
# config): the report reads those when the readings sweep did not run them.
SAME_AS_MAIN = {"default": "reported", "perception-known": "known"}


def _choose(text: str | None, allowed, flag: str) -> list[str]:
    if text is None:
        return list(allowed)
    chosen = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in chosen if x not in allowed]
    if bad or not chosen:
        raise ValueError(f"{flag} {text!r}; allowed: {list(allowed)}")
    return chosen


def studies(args) -> dict:
    """{"<reading>/<experiment>": Study} in run order."""
    out = {}
    for reading in _choose(args.readings, READINGS, "--readings"):
        change = READINGS[reading]
        config = {
            "perception": common.REPORTED_PERCEPTION,
            **common.collision_config(change.get("collision", common.REPORTED_COLLISION)),
            **change.get("config", {}),
        }
        for experiment in _choose(args.experiments, EXPERIMENT_ORDER, "--experiments"):
            out[f"{reading}/{experiment}"] = common.experiment_study(
                args, experiment, args.runs, params=change.get("params"), config=config
            )
    return out


def main(argv=None):
    p = common.parser(__doc__, runs=100, seed=common.EVALUATION_SEED)
    p.add_argument("--readings", default=None, help="run only these readings (default: all)")
    p.add_argument("--experiments", default=None,
                   help="run only these experiments (default: exp2,ablation,exp1)")  # fmt: skip
    args = p.parse_args(argv)
    return common.run_sweep("readings", args, studies(args), argv)


if __name__ == "__main__":
    sys.exit(common.main_guard(main))
