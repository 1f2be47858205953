"""Where the pathwise derivative of a tuning flight grows: per-tick tangents against finite
differences of the trajectory.

On bench/grad.py's scenarios (pillars, seed 3000, 9 drones, known map, the tuner's Config at
temperature 0.05, the paper's gains), forward mode (``jax.jvp`` of ``rollout_scan``, the
same derivative as the reverse pass) gives d pos(t) / d z_gain at every tick. The reference
is the central difference of the same trajectories at small steps h in z: where the flight is
not chaotic, |Δpos(t)| / 2h stays of the size of the tangent until a percept switches (a
waypoint jumps a cell, a jump of pos that 1/h amplifies). ``--held-threshold`` also runs the
soft neighbour weights with their threshold held constant (stop_gradient, the code before
the fix), to show what that did.

    PYTHONPATH=$PWD python bench/grad_trace.py --json docs/tuned/grad-trace.json
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax import apf, tune, tune_objective, use_all_cores
from goflock_jax.params import make_params
from goflock_jax.sim import rollout_scan

TUNED = ("phi_n", "phi_g", "phi_o", "sigma_s", "beta")
TICKS = (30, 60, 90, 120, 150, 180, 210, 240, 270, 299)


def held_threshold_weights(pos, i, k, temperature):
    """apf.soft_neighbour_weights with d_mid held constant (the code before the fix)."""
    m = pos.shape[0]
    d_others = jnp.where(jnp.arange(m) == i, jnp.inf, apf.safe_norm(pos - pos[i]))
    ranked = jnp.sort(jax.lax.stop_gradient(d_others))
    d_mid = 0.5 * (ranked[k - 1] + ranked[k])
    return jnp.where(jnp.arange(m) == i, 0.0, jax.nn.sigmoid((d_mid - d_others) / temperature))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=16)
    ap.add_argument("--seed", type=int, default=3000)
    ap.add_argument("--horizon", type=float, default=10.0)
    ap.add_argument("--trace-scenario", type=int, default=1, help="the one traced per tick")
    ap.add_argument("--gain", default="sigma_s")
    ap.add_argument("--steps", default="1e-5,1e-4,1e-3", help="FD steps h in z")
    ap.add_argument("--held-threshold", action="store_true")
    ap.add_argument("--json", metavar="FILE", required=True)
    args = ap.parse_args(argv)
    use_all_cores()
    settings = tune.TuneSettings(
        scenario="pillars", n_scenarios=args.scenarios, batch=args.scenarios,
        t_max=args.horizon, temperature=0.05, tuned=TUNED,
    )  # fmt: skip
    cfg = tune.tuning_config(settings)
    space, base, obj = tune_objective.GainSpace(TUNED), make_params(), settings.objective
    batch = tune.build_scenarios(base, cfg, "pillars", args.scenarios, args.seed)
    z0 = space.from_params(base)
    gi = TUNED.index(args.gain)
    ticks = [t for t in TICKS if t < cfg.n_ticks]

    def flight(z, w, k, mp):
        traj = rollout_scan(space.to_params(z, base), cfg, w, k, mp)
        return traj.pos, tune_objective.trajectory_loss(obj, w, traj).total

    def tangents(w, k, mp):  # every gain's tangent of one scenario
        return jax.vmap(lambda t: jax.jvp(lambda z: flight(z, w, k, mp), (z0,), (t,))[1])(
            jnp.eye(len(TUNED))
        )

    def traced():
        tpos, tloss = jax.jit(jax.vmap(tangents))(batch.worlds, batch.keys, batch.maps)
        tloss = np.asarray(tloss)  # [B, gain]
        size = np.linalg.norm(np.asarray(tpos), axis=-1).max(-1)  # [B, gain, T]: worst drone
        b = args.trace_scenario
        return {
            "dloss_dz_per_scenario": tloss.tolist(),
            "dloss_dz_batch_mean": dict(zip(TUNED, tloss.mean(0).tolist(), strict=True)),
            "dloss_dz_range": {g: [float(np.min(tloss[:, i])), float(np.max(tloss[:, i]))]
                               for i, g in enumerate(TUNED)},
            "max_dpos_dz_at_end": np.asarray(size[:, :, -1].max(1)).tolist(),
            f"trace_dpos_d{args.gain}": {t: float(size[b, gi, t]) for t in ticks},
        }  # fmt: skip

    out = {"setting": {**vars(args), "ticks": ticks, "nav_hz": cfg.nav_hz}, "fixed": traced()}
    if args.held_threshold:
        fixed_weights = apf.soft_neighbour_weights
        apf.soft_neighbour_weights = held_threshold_weights  # goflock_law looks it up here
        try:
            out["held_threshold"] = traced()
        finally:
            apf.soft_neighbour_weights = fixed_weights
    # central differences of the traced scenario's trajectory at small steps
    b = args.trace_scenario
    one = jax.tree_util.tree_map(lambda x: x[b], (batch.worlds, batch.keys, batch.maps))
    hs = [float(h) for h in args.steps.split(",")]
    e = np.eye(len(TUNED), dtype=np.float32)[gi]
    zs = jnp.asarray(np.stack([z0 + s * h * e for h in hs for s in (1, -1)]))
    pos, loss = jax.jit(jax.vmap(lambda z: flight(z, *one)))(zs)
    pos, loss = np.asarray(pos, np.float64), np.asarray(loss, np.float64)
    out["fd"] = {}
    for j, h in enumerate(hs):
        dpos = np.linalg.norm((pos[2 * j] - pos[2 * j + 1]) / (2 * h), axis=-1).max(-1)
        out["fd"][f"h{h:g}"] = {
            "dloss_dz": float((loss[2 * j] - loss[2 * j + 1]) / (2 * h)),
            f"dpos_d{args.gain}": {t: float(dpos[t]) for t in ticks},
        }
    with open(args.json, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    for name in ("fixed", "held_threshold"):
        if name in out:
            row = out[name][f"trace_dpos_d{args.gain}"]
            print(name, " ".join(f"{row[t]:.3g}" for t in ticks))
    for h, row in out["fd"].items():
        print("fd", h, " ".join(f"{row[f'dpos_d{args.gain}'][t]:.3g}" for t in ticks))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
