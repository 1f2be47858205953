"""Gradient estimators of the tuning objective against central finite differences.

On ``--scenarios`` pillars scenarios at the tuning horizon (known map, 9 drones, the tuner's
objective and temperature), per tuned gain and per estimator of `goflock_jax.tune`: the
estimate, central differences of the same batch-mean loss at two steps (in z = log gain),
sign agreement and relative error, the cost against one forward pass of the batch, and the
XLA temporary memory of the compiled call.

    PYTHONPATH=$PWD python bench/grad.py --horizon 10 --directions 2 --json docs/tuned/grad.json
    python bench/grad.py --table docs/tuned/grad.json     # the markdown table of docs/tuning.md

A large batch runs in ``--chunk`` scenarios per call (one compile; the batch means combined in
float64), so that the reference's standard error, which falls as 1/√scenarios, can resolve a
small derivative: e.g. ``--scenarios 4096 --chunk 128``.

Estimators (tune_estimators.Estimator): pathwise, clipped, trimmed (one vmapped per-scenario
gradient call), truncated (last --truncate s), smoothed-orth-R (R random orthogonal direction sets,
antithetic, common random numbers; R = 1 and 2 and --directions from one call: the R = 1
figures are the first set, "R=1 worst of K" the worst of the K single sets), smoothed-gauss
(--pairs i.i.d. Gaussian antithetic pairs), mixed (pathwise vs smoothed-orth-1), hybrid
(trimmed pathwise; σs and β by central differences at --fd-step, a step other than the
reference's so that the agreement is not by construction). "best_variant" in the JSON: the
variant that passes at the lowest cost, else the one with the most signs right, then the
most gains within tolerance, then the smallest worst relative error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import subprocess
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from goflock_jax import tune, tune_estimators, tune_objective, use_all_cores
from goflock_jax.params import make_params


def cpu_model() -> str:
    """The CPU's model name (lscpu's), else the machine type."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def timed(fn, chunks, *args):
    """fn(*args, batch) on every chunk of scenarios, compiled once on the first: (the chunks'
    outputs as NumPy trees, seconds of the calls after compiling summed, XLA temp bytes of one
    call). A batch of 10 s rollouts is long enough that a call's overheads do not matter."""
    compiled = jax.jit(fn).lower(*args, chunks[0]).compile()
    stats = compiled.memory_analysis()
    outs, seconds = [], 0.0
    for batch in chunks:
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args, batch))
        seconds += time.perf_counter() - t0
        outs.append(jax.tree_util.tree_map(np.asarray, out))
    return outs, seconds, int(stats.temp_size_in_bytes) if stats else None


def chunk_mean(outs) -> np.ndarray:
    """The batch mean from the chunks' means (equal chunks; float64)."""
    return np.mean(np.asarray(outs, np.float64), axis=0)


def scenario_chunks(base, cfg, n: int, chunk: int, seed: int) -> list:
    """Pillars runs 0..n-1 of ``seed`` with their known maps, as ScenarioSets of ``chunk``."""
    batch = tune.build_scenarios(base, cfg, "pillars", n, seed)
    jax.block_until_ready(batch.maps)
    return [batch.take(np.arange(start, start + chunk)) for start in range(0, n, chunk)]


RESOLVED_SE = 2.0  # a derivative is resolved by the batch when |FD| >= 2 standard errors


def agreement(entry: dict, unc: dict | None, h: float, tolerance: float) -> tuple[bool, bool]:
    """(resolved, agrees) of one gain's estimate against central differences at step ``h``.

    Resolved: the difference is at least `RESOLVED_SE` of its standard error over the batch's
    scenarios away from 0 (always, without ``unc``). A resolved gain agrees when it has the
    difference's sign and is within ``tolerance`` of it (relative); an unresolved one, whose
    sign the batch cannot tell, when it is within `RESOLVED_SE` standard errors of it."""
    fd, se = entry[f"fd_h{h}"], (unc or {}).get(f"se_h{h}", 0.0)
    if abs(fd) >= RESOLVED_SE * se:
        return True, entry[f"sign_ok_h{h}"] and entry[f"rel_err_h{h}"] <= tolerance
    return False, abs(entry["estimate"] - fd) <= RESOLVED_SE * se


def markdown_table(result: dict) -> str:
    """The agreement table of a --json result: per variant, each gain's estimate with its
    relative error against central differences at the reference step, the sign check, the
    issue's test (every gain within tolerance), the same test on the gains the batch resolves
    (`agreement`), cost."""
    st = result["setting"]
    h, gains, tol = st["reference_step"], st["tuned"], st["tolerance"]
    other = [x for x in st["fd_steps"] if x != h]
    unc = result.get("fd_uncertainty") or {}
    head = ("| variant | " + " | ".join(gains) + " | all within tolerance"
            + " | resolved within tolerance, the rest within 2 SE | cost (forwards) |")  # fmt: skip
    lines = [head, "|" + "---|" * (len(gains) + 4)]
    fd = result["variants"]["pathwise"]["per_gain"]
    for step in st["fd_steps"]:
        cells = " | ".join(f"{fd[g][f'fd_h{step}']:+.4f}" for g in gains)
        lines.append(f"| central differences, h = {step} | {cells} | – | – | {2 * len(gains)} |")
    if unc:  # the scenarios' spread: how well a batch of this size pins the derivative down
        b = st["scenarios"]
        for step in st["fd_steps"]:
            cells = " | ".join(f"±{unc[g][f'se_h{step}']:.4f}" for g in gains)
            label = f"standard error of the above ({b} scenarios), h = {step}"
            lines.append(f"| {label} | {cells} | – | – | – |")
        cells = " | ".join("yes" if agreement(fd[g], unc[g], h, tol)[0] else "no" for g in gains)
        lines.append(f"| resolved (\\|FD\\| ≥ {RESOLVED_SE:g} SE), h = {h} | {cells} | – | – | – |")
    for name, row in result["variants"].items():
        cells, agree = [], []
        for g in gains:
            e = row["per_gain"][g]
            resolved, ok = agreement(e, unc.get(g), h, tol)
            agree.append(ok)
            if resolved:
                mark = "" if e[f"sign_ok_h{h}"] else " ✗sign"
                cells.append(f"{e['estimate']:+.3f} ({100 * e[f'rel_err_h{h}']:.0f} %{mark})")
            else:
                n_se = abs(e["estimate"] - e[f"fd_h{h}"]) / unc[g][f"se_h{h}"]
                cells.append(f"{e['estimate']:+.3f} ({n_se:.1f} SE)")
        ok = "yes" if row["passes"] else "no"
        cost = f"{row['cost_vs_forward']:.1f}"
        resolved_ok = "yes" if all(agree) else "no"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {ok} | {resolved_ok} | {cost} |")
    note = f"relative error against h = {h}" + (f" (the other step: {other})" if other else "")
    note += "; a gain the batch does not resolve: its distance to the difference in standard errors"
    return "\n".join(lines) + f"\n\n({note})\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=16)
    ap.add_argument("--chunk", type=int, default=0,
                    help="scenarios per call (divides --scenarios; 0: all)")  # fmt: skip
    ap.add_argument("--seed", type=int, default=3000, help="scenario seed (not a tuning seed)")
    ap.add_argument("--horizon", type=float, default=tune.TuneSettings.t_max)
    ap.add_argument("--temperature", type=float, default=tune.TuneSettings.temperature)
    ap.add_argument("--tune", default="phi_n,phi_g,phi_o,sigma_s,beta")
    ap.add_argument("--steps", default="0.1,0.3", help="finite-difference steps h in z")
    ap.add_argument("--sigma", type=float, default=tune_estimators.BENCH_SIGMA,
                    help="σ of the smoothed-orth-R and smoothed-gauss variants")  # fmt: skip
    ap.add_argument("--directions", type=int, default=4, help="orthogonal sets (max)")
    ap.add_argument("--pairs", type=int, default=10, help="i.i.d. Gaussian antithetic pairs")
    ap.add_argument("--extra-sigma", type=float, action="append", default=[],
                    help="also smoothed-orth-R at this σ (smoothed-orth-R-sigmaS)")  # fmt: skip
    ap.add_argument("--truncate", type=float, default=tune_estimators.Estimator.truncate_s)
    ap.add_argument("--tolerance", type=float, default=0.25)
    ap.add_argument("--fd-step", type=float, default=tune_estimators.Estimator.fd_step,
                    help="hybrid: central-difference step of σs and β in z")  # fmt: skip
    ap.add_argument(
        "--collision-weight",
        type=float,
        default=tune_objective.Objective.w_collision,
        help="the objective's collision step K (0: measure the smooth terms only)",
    )
    ap.add_argument("--json", metavar="FILE", help="write the measurements here")
    ap.add_argument("--table", metavar="FILE", help="print the markdown table of a --json file")
    args = ap.parse_args(argv)
    if args.table:
        with open(args.table) as f:
            print(markdown_table(json.load(f)))
        return 0
    if not args.json:
        ap.error("--json FILE (or --table FILE) is required")
    chunk = args.chunk or args.scenarios
    if args.scenarios < 1 or chunk < 1 or args.scenarios % chunk:
        ap.error(f"--chunk {args.chunk} must divide --scenarios {args.scenarios} (>= 1)")
    use_all_cores()

    tuned = tuple(n.strip() for n in args.tune.split(","))
    settings = tune.TuneSettings(
        scenario="pillars", n_scenarios=args.scenarios, batch=args.scenarios,
        t_max=args.horizon, temperature=args.temperature, tuned=tuned,
        objective=tune_objective.Objective(w_collision=args.collision_weight),
    )  # fmt: skip
    tune.validate_settings(settings)
    cfg = tune.tuning_config(settings)
    obj, space, base = settings.objective, tune_objective.GainSpace(tuned), make_params()
    t0 = time.perf_counter()
    chunks = scenario_chunks(base, cfg, args.scenarios, chunk, args.seed)
    setup_s = time.perf_counter() - t0
    z0 = space.from_params(base)
    n = len(tuned)
    steps = [float(h) for h in args.steps.split(",")]

    def population(zs, batch):
        return tune_objective.population_objective(zs, base, batch, cfg, obj, space).total

    def per_scenario(zs, batch):
        """f32[P, B]: every candidate's objective on every scenario (while form)."""

        def member(z):
            params = space.to_params(z, base)
            return tune_objective.scenario_losses(
                params, cfg, obj, batch.worlds, batch.keys, batch.maps, "while", batch.physics
            ).total

        return jax.vmap(member)(zs)

    def path_grads(z, batch, truncate_s=None):
        terms, g = tune_estimators.per_scenario_grads(z, base, batch, cfg, obj, space, truncate_s)
        return terms.total, g

    # forward: one batch at z0 (the cost unit), while form as the tuner's zeroth-order calls
    fwd, t_fwd, m_fwd = timed(population, chunks, z0[None])
    loss0 = float(chunk_mean(fwd)[0])
    # central differences of the same batch-mean loss, every gain and step in one call
    eye = np.eye(n, dtype=np.float32)
    fd_z = np.concatenate([np.concatenate([z0 + h * eye, z0 - h * eye]) for h in steps])
    fd_totals, t_fd, m_fd = timed(per_scenario, chunks, jnp.asarray(fd_z))
    tot = np.concatenate(fd_totals, axis=1, dtype=np.float64).reshape(len(steps), 2, n, -1)
    fd_b = {h: (tot[k, 0] - tot[k, 1]) / (2 * h) for k, h in enumerate(steps)}  # [gain, B]
    fd = {h: fd_b[h].mean(axis=1) for h in steps}

    est, cost, mem = {}, {}, {}
    # pathwise family from one per-scenario gradient call
    path, t_path, m_path = timed(path_grads, chunks, z0)
    grads = np.concatenate([g for _, g in path])
    for name in ("pathwise", "clipped", "trimmed"):
        est[name] = np.asarray(tune_estimators.combine_pathwise(jnp.asarray(grads), name))
        cost[name], mem[name] = t_path / t_fwd, m_path
    scan_loss = float(np.mean(np.concatenate([t for t, _ in path])))
    trunc, t_tr, m_tr = timed(partial(path_grads, truncate_s=args.truncate), chunks, z0)
    est["truncated"] = np.concatenate([g for _, g in trunc]).mean(axis=0)
    cost["truncated"], mem["truncated"] = t_tr / t_fwd, m_tr

    # smoothed, orthogonal sets: one call with every set, the estimates of the first R sets
    sig, big_r = args.sigma, args.directions
    u = tune_estimators.smoothing_directions(jax.random.PRNGKey(1), n, big_r)
    j = u.shape[0]

    def smoothed_sets(sigma):
        """(the R sets' estimates at σ, seconds per candidate, temp bytes): one call."""
        zs = jnp.concatenate([z0[None], z0 + sigma * u, z0 - sigma * u])
        outs, t, m = timed(population, chunks, zs)
        total = chunk_mean(outs)
        up, down = total[1 : 1 + j], total[1 + j :]
        sets = [
            np.asarray(tune_estimators.smoothed_from_losses(
                u[r * n : (r + 1) * n], up[r * n : (r + 1) * n], down[r * n : (r + 1) * n], sigma
            ))
            for r in range(big_r)
        ]  # fmt: skip
        return sets, t / zs.shape[0], m

    per_set, t_member, m_sm = smoothed_sets(sig)
    for r in sorted({1, 2, big_r}):
        if r <= big_r:
            est[f"smoothed-orth-{r}"] = np.mean(per_set[:r], axis=0)
            cost[f"smoothed-orth-{r}"] = (2 * n * r + 1) * t_member / t_fwd
            mem[f"smoothed-orth-{r}"] = m_sm
    for sig_x in args.extra_sigma:  # the same directions at another σ
        sets_x, t_x, m_x = smoothed_sets(sig_x)
        for r in sorted({1, big_r}):
            name = f"smoothed-orth-{r}-sigma{sig_x:g}"
            est[name] = np.mean(sets_x[:r], axis=0)
            cost[name] = (2 * n * r + 1) * t_x / t_fwd
            mem[name] = m_x
    # smoothed, i.i.d. Gaussian antithetic pairs
    eps = jax.random.normal(jax.random.PRNGKey(2), (args.pairs, n))
    zg = jnp.concatenate([z0[None], z0 + sig * eps, z0 - sig * eps])
    g_outs, t_g, m_g = timed(population, chunks, zg)
    g_total = chunk_mean(g_outs)
    gp, gm = g_total[1 : 1 + args.pairs], g_total[1 + args.pairs :]
    est["smoothed-gauss"] = np.asarray(tune_estimators.smoothed_from_losses(eps, gp, gm, sig))
    cost["smoothed-gauss"], mem["smoothed-gauss"] = t_g / t_fwd, m_g
    hyb = tune_estimators.Estimator("hybrid", fd_step=args.fd_step)
    idx = tune_estimators.fd_indices(hyb, space)
    est["hybrid"] = est["trimmed"].copy()
    cost["hybrid"], mem["hybrid"] = cost["trimmed"], m_path
    if idx:
        fd_hyb, t_hyb, m_hyb = timed(
            lambda z, batch: tune_estimators.central_differences(
                z, idx, args.fd_step, base, batch, cfg, obj, space
            ),
            chunks,
            z0,
        )
        est["hybrid"][idx] = chunk_mean(fd_hyb)
        cost["hybrid"] += t_hyb / t_fwd
        mem["hybrid"] = max(m_path or 0, m_hyb or 0)
    est["mixed"] = np.asarray(
        tune_estimators.mix(jnp.asarray(est["pathwise"]), jnp.asarray(per_set[0]))
    )
    cost["mixed"] = cost["pathwise"] + cost["smoothed-orth-1"]
    mem["mixed"] = max(m_path or 0, m_sm or 0)

    ref_h = min(steps, key=lambda h: abs(h - sig))
    rows = {}
    for name, g in est.items():
        per_gain = {}
        for i, gain in enumerate(tuned):
            entry = {"estimate": float(g[i])}
            for h in steps:
                entry[f"fd_h{h}"] = float(fd[h][i])
                entry[f"sign_ok_h{h}"] = bool(np.sign(g[i]) == np.sign(fd[h][i]))
                entry[f"rel_err_h{h}"] = float(abs(g[i] - fd[h][i]) / max(abs(fd[h][i]), 1e-12))
            per_gain[gain] = entry
        ok = all(
            e[f"sign_ok_h{ref_h}"] and e[f"rel_err_h{ref_h}"] <= args.tolerance
            for e in per_gain.values()
        )
        rows[name] = {"per_gain": per_gain, "cost_vs_forward": cost[name],
                      "xla_temp_bytes": mem[name], "passes": ok}  # fmt: skip

    def rank(name):
        e = rows[name]["per_gain"].values()
        signs = sum(x[f"sign_ok_h{ref_h}"] for x in e)
        within = sum(x[f"sign_ok_h{ref_h}"] and x[f"rel_err_h{ref_h}"] <= args.tolerance for x in e)
        worst = max(x[f"rel_err_h{ref_h}"] for x in e)
        return (not rows[name]["passes"], -signs, -within, worst, rows[name]["cost_vs_forward"])

    best = min(rows, key=rank)
    # the single R = 1 sets: how often one set (what one tuner step uses) passes
    single = []
    for g in per_set:
        rel = np.abs(g - fd[ref_h]) / np.maximum(np.abs(fd[ref_h]), 1e-12)
        single.append(bool(np.all((np.sign(g) == np.sign(fd[ref_h])) & (rel <= args.tolerance))))
    per_scenario = {
        gain: {"min": float(grads[:, i].min()), "max": float(grads[:, i].max())}
        for i, gain in enumerate(tuned)
    }
    b = args.scenarios
    fd_uncertainty = {
        gain: {
            **{f"fd_h{h}": float(fd[h][i]) for h in steps},
            # the spread of the scenarios' own differences: standard error of the batch mean
            **{f"se_h{h}": float(fd_b[h][i].std(ddof=1) / np.sqrt(b)) for h in steps},
            **{f"scenarios_with_the_sign_h{h}":
               int(np.sum(np.sign(fd_b[h][i]) == np.sign(fd[h][i]))) for h in steps},
            "step_difference": float(fd[steps[-1]][i] - fd[steps[0]][i]),
        }
        for i, gain in enumerate(tuned)
    }  # fmt: skip
    out = {
        "setting": {
            "scenario": "pillars", "scenarios": args.scenarios, "chunk": chunk, "seed": args.seed,
            "agents": 9, "horizon_s": args.horizon, "temperature": args.temperature,
            "tuned": list(tuned), "fd_steps": steps, "reference_step": ref_h, "sigma": sig,
            "tolerance": args.tolerance, "truncate_s": args.truncate, "pairs": args.pairs,
            "fd_step": args.fd_step, "extra_sigmas": args.extra_sigma,
            "config": dict(settings.config),
            "objective": dataclasses.asdict(obj), "perception": cfg.perception,
        },
        "loss": {"while_form": loss0, "scan_form": scan_loss},
        "forward_s": t_fwd, "forward_xla_temp_bytes": m_fwd,
        "fd_s": t_fd, "fd_xla_temp_bytes": m_fd, "setup_s": setup_s,
        "variants": rows,
        "best_variant": best,
        "smoothed_orth_single_sets": {
            "estimates": [dict(zip(tuned, map(float, g), strict=True)) for g in per_set],
            "passing": single,
        },
        "pathwise_per_scenario_range": per_scenario,
        "fd_uncertainty": fd_uncertainty,
        "machine": {
            "cpu": cpu_model(),
            "load": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
            "jax": jax.__version__,
        },
    }  # fmt: skip
    with open(args.json, "w") as f:
        json.dump(out, f, indent=2)
        f.write("\n")
    print(f"loss {loss0:.5f}; FD h={ref_h}: " + ", ".join(
        f"{g} {fd[ref_h][i]:+.3f}" for i, g in enumerate(tuned)))  # fmt: skip
    for name, row in rows.items():
        vals = ", ".join(f"{row['per_gain'][g]['estimate']:+.3f}" for g in tuned)
        print(f"{name:18s} {vals}  cost {row['cost_vs_forward']:.2f}x  "
              f"{'PASS' if row['passes'] else 'fail'}")  # fmt: skip
    print(f"best: {best}; wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
