"""Tuning the gains over batches of scenarios: gradient descent (optax) through the smooth,
differentiable rollout, and evolution strategies (evosax) on the exact one.

The objective (`tune_objective`: the loss terms, and the coordinates z the methods search)
and the gradient estimators (`tune_estimators`) have their own modules; this one holds the
settings, the scenario sets, the methods and the files of a tuning study.

Gradient tuning: optax.chain(clip_by_global_norm, adam) on an estimate of the gradient of the
mean objective of a minibatch of ``batch`` training scenarios per step (smooth form), by
``TuneSettings.estimator`` (`tune_estimators.Estimator`: by default randomized smoothing over
two orthogonal direction sets, the best measured by bench/grad.py; or autodiff through
``rollout_scan``, plain, per-scenario clipped, trimmed or truncated, or the hybrid of trimmed
autodiff and central differences for σs and β).
Evolution strategies (CMA-ES, SNES, OpenAI-ES from evosax): each generation evaluates the
population (plus the current mean, logged as "loss") on one minibatch of ``batch`` scenarios
shared by every member (common random numbers) in one vmapped call of the exact form
(temperature 0, the while-loop ``rollout``). With a validation set (``n_val``), the current
gains (iterate or ES mean) are evaluated on it in the exact form every ``val_every`` steps and
after the last, and the tuned gains are the best validated ones; without, the last ones.

The known maps of the training scenarios (rasterised and planned, they depend only on the
world and δ) are computed when a minibatch first draws the scenario (`LazyScenarios`) and
passed to every rollout.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from goflock_jax import geometry, native, scenarios, tune_estimators, tune_objective
from goflock_jax import world as world_lib
from goflock_jax.checks import check_params
from goflock_jax.extras import require
from goflock_jax.params import (
    Config,
    PlannerConfig,
    config_settings,
    make_config,
    make_params,
    params_to_dict,
    validate_config,
    with_settings,
)
from goflock_jax.physics import Physics, broadcast_physics, make_physics, validate_physics
from goflock_jax.sim import initial_perception
from goflock_jax.types import (
    Params,
    World,
)

METHODS = ("grad", "cmaes", "snes", "openes")
ES_METHODS = METHODS[1:]


# ----------------------------------------------------------------------------------------------
# Settings and scenario sets


@dataclasses.dataclass(frozen=True)
class TuneSettings:
    """One tuning run.

    method       grad | cmaes | snes | openes
    scenario     a scenarios.SCENARIOS generator; training world r uses the seed
                 experiment.world_seed(seed, r) and noise key fold_in(PRNGKey(seed), r), as
                 run r of ``goflock run --seed SEED`` (held-out evaluation uses another seed)
    n_scenarios  training scenarios
    batch        scenarios per Adam step / per generation (a fresh random subset each time)
    steps        Adam steps, or ES generations
    t_max        tuning horizon (s)
    temperature  smooth-surrogate temperature of the gradient method (ES use the exact form)
    lr, clip     Adam learning rate (in z: relative change per step) and global-norm clip
    popsize      ES population; sigma: initial ES step size in z
    estimator    the grad method's gradient estimator (`tune_estimators.Estimator`;
                 bench/grad.py measures them against finite differences, docs/tuning.md has
                 the table)
    n_val        validation scenarios (0: none), seed ``val_seed`` (default seed + 1000),
                 evaluated on the exact objective (temperature 0) every ``val_every`` steps
                 and after the last; the tuned gains are the best validated ones
    config       Config overrides (e.g. grid_cell) applied before the tuning-specific fields
    physics      Physics overrides (field, number) flown by every training, validation and
                 held-out rollout (e.g. max_accel, pos_noise_std); the rest the defaults
    """

    method: str = "grad"
    scenario: str = "pillars"
    n_scenarios: int = 512
    batch: int = 8
    steps: int = 30
    seed: int = 0
    t_max: float = 20.0
    temperature: float = 0.05
    lr: float = 0.05
    clip: float = 1.0
    popsize: int = 12
    sigma: float = 0.2
    tuned: tuple[str, ...] = tune_objective.DEFAULT_TUNED
    n_agents: int | None = None
    objective: tune_objective.Objective = tune_objective.Objective()
    estimator: tune_estimators.Estimator = dataclasses.field(
        default_factory=lambda: tune_estimators.Estimator()
    )
    n_val: int = 64
    val_seed: int | None = None
    val_every: int = 5
    config: tuple[tuple[str, object], ...] = ()
    physics: tuple[tuple[str, float], ...] = ()

    @property
    def physics_model(self) -> Physics:
        """The validated Physics of the tuning rollouts (scalar leaves)."""
        return make_physics(**dict(self.physics))

    @property
    def validation_seed(self) -> int:
        return self.seed + 1000 if self.val_seed is None else self.val_seed


def validate_settings(s: TuneSettings) -> TuneSettings:
    """Raise ValueError naming the first bad setting (nothing compiles here)."""
    if s.method not in METHODS:
        raise ValueError(f"--method {s.method!r}; allowed: {list(METHODS)}")
    if s.scenario not in scenarios.SCENARIOS:
        raise ValueError(f"--scenario {s.scenario!r}; allowed: {sorted(scenarios.SCENARIOS)}")
    for name, flag in (("n_scenarios", "--scenarios"), ("batch", "--batch"),
                       ("steps", "--steps/--generations")):  # fmt: skip
        value = getattr(s, name)
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
            raise ValueError(f"{flag} {value!r} must be an integer in [1, inf)")
    if s.batch > s.n_scenarios:
        raise ValueError(f"--batch {s.batch} must be at most --scenarios {s.n_scenarios}")
    for name, flag in (("t_max", "--horizon"), ("lr", "--lr"), ("clip", "--clip"),
                       ("sigma", "--sigma")):  # fmt: skip
        value = getattr(s, name)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{flag} {value!r} must be a finite number in (0, inf)")
    if s.method == "grad" and not (math.isfinite(s.temperature) and s.temperature > 0):
        raise ValueError(
            f"--temperature {s.temperature!r} must be > 0 for --method grad (the exact form, "
            "temperature 0, has zero or undefined gradients at its thresholds)"
        )
    if s.method in ES_METHODS:
        require("evosax", "tune")
    if s.method in ES_METHODS and not (isinstance(s.popsize, int) and s.popsize >= 2):
        raise ValueError(f"--popsize {s.popsize!r} must be an integer in [2, inf)")
    if s.method == "openes" and s.popsize % 2:
        raise ValueError(f"--popsize {s.popsize} must be even for openes (antithetic sampling)")
    if s.n_agents is not None and s.n_agents < 2:
        raise ValueError(f"--agents {s.n_agents} must be an integer in [2, inf)")
    for name, flag, low in (("n_val", "--validation", 0), ("val_every", "--validate-every", 1)):
        value = getattr(s, name)
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= low):
            raise ValueError(f"{flag} {value!r} must be an integer in [{low}, inf)")
    if s.n_val and s.validation_seed == s.seed:
        raise ValueError(f"--validation-seed {s.validation_seed} must differ from --seed")
    if not isinstance(s.estimator, tune_estimators.Estimator):
        raise ValueError(
            f"TuneSettings.estimator must be a tune_estimators.Estimator, not {s.estimator!r}"
        )
    tune_objective.check_tuned(s.tuned)
    for name, value in s.physics:
        if np.ndim(value) != 0:
            raise ValueError(f"--set {name}: tuning takes one number per Physics field")
    validate_physics(s.physics_model, tuning_config(s))  # Config checks, then Physics
    return s


def tuning_config(s: TuneSettings, exact: bool | None = None) -> Config:
    """The Config of tuning rollouts: scenario grid, horizon, no stop on collision (pass unless
    contact is set), the smooth temperature for the gradient method (exact form for ES, or
    when exact=True), and the kernels resolved once (``native.resolve``)."""
    over = config_settings(dict(s.config))
    cell = over.get("planner.grid_cell", PlannerConfig.grid_cell)
    if "planner.grid_shape" not in over:
        over["planner.grid_shape"] = geometry.grid_shape_for_bounds(
            scenarios.SCENARIO_BOUNDS[s.scenario], cell
        )
    if exact is None:
        exact = s.method != "grad"
    if over.get("collision_response", "pass") == "stop":
        raise ValueError(
            "Config.collision_response = 'stop' cannot be tuned (a collision freezes the flock, "
            "a step the gradient cannot see); allowed: ['pass', 'contact']"
        )
    over.update(
        t_max=float(s.t_max), collision_response=over.get("collision_response", "pass"),
        smooth_temperature=0.0 if exact else float(s.temperature),
    )  # fmt: skip
    cfg = validate_config(make_config(over))
    return with_settings(cfg, kernels=native.resolve(cfg.kernels))


def scenario_worlds(scenario: str, n: int, seed: int, n_agents=None) -> tuple[World, jax.Array]:
    """Worlds and keys of runs 0..n-1 of ``goflock run --scenario S --seed SEED``."""
    from goflock_jax.experiment import ScenarioSource, Study, run_keys

    study = Study(
        params=make_params(), cfg=Config(), scenario=scenario, runs=n, seed=seed,
        n_agents=n_agents,
    )  # fmt: skip
    source = ScenarioSource(study)
    worlds = world_lib.stack_worlds([source.world(r)[0] for r in range(n)])
    return worlds, run_keys(jax.random.PRNGKey(seed), range(n))


def precompute_maps(params: Params, cfg: Config, worlds: World, keys, chunk: int = 8):
    """`initial_perception` of every scenario (known map: depends on the world and δ only)."""
    check_params(params, cfg)
    fn = jax.jit(jax.vmap(lambda w, k: initial_perception(params, cfg, w, k)))
    n = keys.shape[0]
    parts = []
    for start in range(0, n, chunk):
        idx = np.arange(start, min(start + chunk, n))
        idx = np.concatenate([idx, np.full(chunk - len(idx), idx[-1])])
        sub_w = jax.tree_util.tree_map(lambda x, i=idx: x[i], worlds)
        out = fn(sub_w, keys[idx])
        keep = min(chunk, n - start)
        parts.append(jax.tree_util.tree_map(lambda x, m=keep: x[:m], out))
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *parts)


def build_scenarios(
    params: Params, cfg: Config, scenario: str, n: int, seed: int, n_agents=None,
    physics: Physics | None = None,
) -> tune_objective.ScenarioSet:  # fmt: skip
    """Runs 0..n-1 of ``seed`` with their known maps; physics (scalar leaves) is given to
    every scenario (f32[n] leaves; None: the defaults)."""
    worlds, keys = scenario_worlds(scenario, n, seed, n_agents)
    maps = precompute_maps(params, cfg, worlds, keys)
    batched = None if physics is None else broadcast_physics(physics, n)
    return tune_objective.ScenarioSet(worlds, keys, maps, batched)


class LazyScenarios:
    """A large training set whose known maps are computed the first time a minibatch draws a
    scenario (0.6-1.2 s each: a 512-scenario set would spend minutes on maps never used).
    ``take(idx)`` returns a `tune_objective.ScenarioSet`, as its ``take`` does, with
    ``physics`` (scalar leaves; None: the defaults) given to every scenario."""

    def __init__(self, params, cfg, scenario: str, n: int, seed: int, n_agents=None, chunk=8,
                 physics: Physics | None = None):  # fmt: skip
        self.params, self.cfg, self.chunk, self.physics = params, cfg, chunk, physics
        self.worlds, self.keys = scenario_worlds(scenario, n, seed, n_agents)
        self.maps: dict[int, object] = {}

    @property
    def size(self) -> int:
        return self.keys.shape[0]

    def take(self, idx) -> tune_objective.ScenarioSet:
        idx = [int(i) for i in np.asarray(idx)]
        missing = sorted(set(idx) - set(self.maps))
        if missing:
            sub = jnp.asarray(missing)
            worlds = jax.tree_util.tree_map(lambda x: x[sub], self.worlds)
            maps = precompute_maps(self.params, self.cfg, worlds, self.keys[sub], self.chunk)
            for j, i in enumerate(missing):
                self.maps[i] = jax.tree_util.tree_map(lambda x, j=j: x[j], maps)
        sel = jnp.asarray(idx)
        physics = None if self.physics is None else broadcast_physics(self.physics, len(idx))
        return tune_objective.ScenarioSet(
            jax.tree_util.tree_map(lambda x: x[sel], self.worlds), self.keys[sel],
            jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[self.maps[i] for i in idx]),
            physics,
        )  # fmt: skip


# ----------------------------------------------------------------------------------------------
# Tuning


@dataclasses.dataclass
class TuneResult:
    """Outcome of a tuning run. log: one dict per step (step, minibatch loss, the terms, each
    gain, the validation figures when evaluated (NaN otherwise) and the best so far, the wall
    time so far and the simulations so far). params: the best validated gains (the last
    iterate / ES mean when there is no validation set); best_step: the step they come from."""

    method: str
    params: Params
    initial: Params
    log: list[dict]
    wall_time_s: float
    setup_time_s: float
    simulations: int
    settings: TuneSettings
    best_step: int | None = None
    validation: dict | None = None


def _log_row(step, terms, params, t0, sims, extra=None) -> dict:
    row = {"step": step, "loss": float(terms.total)}
    row |= {f"term_{k}": float(getattr(terms, k)) for k in tune_objective.TERM_NAMES[1:]}
    row |= {k: float(v) for k, v in params_to_dict(params).items() if k != "delta"}
    row |= extra or {}
    row |= {"elapsed_s": time.perf_counter() - t0, "simulations": sims}
    return row


class Validator:
    """The exact objective (temperature 0, while-loop rollouts, the tuning horizon) of gains on
    a fixed validation set, and the best gains seen so far (lowest validated total)."""

    def __init__(self, settings: TuneSettings, val: tune_objective.ScenarioSet, cfg_exact: Config):
        self.val = val
        self.best_total, self.best_params, self.best_step = math.inf, None, None
        self.best_terms, self.history = None, []
        obj = settings.objective
        self._fn = jax.jit(
            lambda p, b: tune_objective.batch_objective(
                p, cfg_exact, obj, b.worlds, b.keys, b.maps, "while", b.physics
            )
        )

    def __call__(self, step: int, params: Params) -> dict:
        terms = jax.tree_util.tree_map(float, self._fn(params, self.val))
        self.history.append({"step": step, **dataclasses.asdict(terms)})
        if terms.total < self.best_total:
            self.best_total, self.best_params, self.best_step = terms.total, params, step
            self.best_terms = dataclasses.asdict(terms)
        return {"val_loss": terms.total, "val_collision": terms.collision,
                "val_progress": terms.progress, "best_val": self.best_total}  # fmt: skip


_NO_VAL = {"val_loss": math.nan, "val_collision": math.nan, "val_progress": math.nan}


def _validate(validator, step, last, every, params) -> dict:
    if validator is None:
        return {}
    if step % every == 0 or last:
        return validator(step, params)
    return _NO_VAL | {"best_val": validator.best_total}


def tune(
    settings: TuneSettings, initial: Params | None = None, train=None,
    progress: bool = True, log_path: str | Path | None = None, cfg: Config | None = None,
    val: tune_objective.ScenarioSet | None = None,
) -> TuneResult:  # fmt: skip
    """Run one tuning (``settings.method``) from ``initial`` (paper defaults) over ``train``
    (a `tune_objective.ScenarioSet` or `LazyScenarios`; built from the settings when None,
    with its maps computed as minibatches draw them). Validation on ``val`` (built from the
    settings when train is None and settings.n_val > 0). Writes the log CSV after every step
    when log_path. cfg: the rollouts' Config (default `tuning_config(settings)`; given with
    ``train`` for hand-built scenario sets)."""
    validate_settings(settings)
    initial = make_params() if initial is None else initial
    cfg = tuning_config(settings) if cfg is None else validate_config(cfg)
    check_params(initial, cfg)
    t0 = time.perf_counter()
    if train is None:
        physics = settings.physics_model
        train = LazyScenarios(
            initial, cfg, settings.scenario, settings.n_scenarios, settings.seed,
            settings.n_agents, physics=physics,
        )  # fmt: skip
        if settings.n_val:
            val = build_scenarios(
                initial, cfg, settings.scenario, settings.n_val, settings.validation_seed,
                settings.n_agents, physics,
            )  # fmt: skip
            jax.block_until_ready(val.maps)
    setup = time.perf_counter() - t0
    cfg_exact = with_settings(cfg, smooth_temperature=0.0)
    validator = None if val is None else Validator(settings, val, cfg_exact)
    runner = _tune_grad if settings.method == "grad" else _tune_es
    params, log, sims = runner(settings, cfg, initial, train, progress, log_path, t0, validator)
    best_step, validation = None, None
    if validator is not None:
        params, best_step = validator.best_params, validator.best_step
        validation = {"seed": settings.validation_seed, "runs": val.size,
                      "best_step": best_step, "objective": validator.best_terms,
                      "curve": validator.history}  # fmt: skip
    return TuneResult(
        method=settings.method, params=params, initial=initial, log=log,
        wall_time_s=time.perf_counter() - t0, setup_time_s=setup, simulations=sims,
        settings=settings, best_step=best_step, validation=validation,
    )  # fmt: skip


def _minibatches(settings: TuneSettings, n: int):
    rng = np.random.default_rng([settings.seed, 7919])
    while True:
        yield np.sort(rng.choice(n, size=settings.batch, replace=False))


def _tune_grad(settings, cfg, initial, train, progress, log_path, t0, validator=None):
    space = tune_objective.GainSpace(settings.tuned)
    est = settings.estimator
    opt = optax.chain(optax.clip_by_global_norm(settings.clip), optax.adam(settings.lr))
    update = jax.jit(opt.update)
    z = space.from_params(initial)
    opt_state = opt.init(z)
    log, sims = [], 0
    batches = _minibatches(settings, train.size)
    key = jax.random.PRNGKey(settings.seed)
    bar = tqdm(range(settings.steps), desc=f"grad ({est.name})", unit="step",
               disable=not progress)  # fmt: skip
    for k in bar:
        batch = train.take(next(batches))
        params = space.to_params(z, initial)
        extra = _validate(validator, k, False, settings.val_every, params)
        terms, grad, used = tune_estimators.estimate_gradient(
            est, z, initial, batch, cfg, settings.objective, space, jax.random.fold_in(key, k)
        )
        updates, opt_state = update(grad, opt_state, z)
        z = optax.apply_updates(z, updates)
        sims += used * settings.batch
        extra |= {"grad_norm": float(optax.tree.norm(grad))}
        log.append(_log_row(k, terms, params, t0, sims, extra))
        bar.set_postfix(_postfix(terms, extra))
        if log_path:
            write_log(log, log_path)
    final = space.to_params(z, initial)
    if validator is not None:  # the iterate after the last step
        validator(settings.steps, final)
    return final, log, sims


def _postfix(terms, extra) -> dict:
    """Progress bar: minibatch loss now, this generation's best member (ES), the latest
    validation figure and the best validated so far."""
    out = {"loss": f"{float(terms.total):.4f}"}
    if "pop_best" in extra:
        out["gen_best"] = f"{extra['pop_best']:.4f}"
    if "best_val" in extra:
        last = extra["val_loss"]
        if not math.isnan(last):
            out["val"] = f"{last:.4f}"
        out["best_val"] = f"{extra['best_val']:.4f}"
    return out


def make_strategy(method: str, popsize: int, n_dims: int, sigma: float, lr: float = 0.05):
    """(evosax strategy, its params) for an ES method name."""
    ea = require("evosax.algorithms", "tune")

    dummy = jnp.zeros(n_dims, jnp.float32)
    if method == "cmaes":
        es = ea.CMA_ES(population_size=popsize, solution=dummy)
    elif method == "snes":
        es = ea.SNES(population_size=popsize, solution=dummy)
    elif method == "openes":
        es = ea.Open_ES(population_size=popsize, solution=dummy, optimizer=optax.adam(lr))
    else:
        raise ValueError(f"unknown ES method {method!r}; allowed: {list(ES_METHODS)}")
    es_params = es.default_params.replace(std_init=jnp.asarray(sigma, jnp.float32))
    return es, es_params


def _tune_es(settings, cfg, initial, train, progress, log_path, t0, validator=None):
    space = tune_objective.GainSpace(settings.tuned)
    es, es_params = make_strategy(
        settings.method, settings.popsize, len(space.tuned), settings.sigma, settings.lr
    )
    key = jax.random.PRNGKey(settings.seed)
    key, k_init = jax.random.split(key)
    state = es.init(k_init, space.from_params(initial), es_params)
    log, sims = [], 0
    batches = _minibatches(settings, train.size)
    bar = tqdm(range(settings.steps), desc=settings.method, unit="gen", disable=not progress)
    for g in bar:
        key, k_ask, k_tell = jax.random.split(key, 3)
        pop, state = es.ask(k_ask, state, es_params)
        mean = state.mean
        extra = _validate(validator, g, False, settings.val_every, space.to_params(mean, initial))
        batch = train.take(next(batches))
        zs = jnp.concatenate([mean[None], pop])
        terms = tune_objective.population_objective(
            zs, initial, batch, cfg, settings.objective, space
        )
        fitness = terms.total[1:]
        state, _ = es.tell(k_tell, pop, fitness, state, es_params)
        sims += (settings.popsize + 1) * settings.batch
        mean_terms = jax.tree_util.tree_map(lambda x: x[0], terms)
        extra |= {"pop_mean": float(jnp.mean(fitness)), "pop_best": float(jnp.min(fitness))}
        log.append(_log_row(g, mean_terms, space.to_params(mean, initial), t0, sims, extra))
        bar.set_postfix(_postfix(mean_terms, extra))
        if log_path:
            write_log(log, log_path)
    final = space.to_params(state.mean, initial)
    if validator is not None:
        validator(settings.steps, final)
    return final, log, sims


# ----------------------------------------------------------------------------------------------
# Evaluation and files


def evaluate_objective(
    params_by_name: dict[str, Params], settings: TuneSettings, seed: int, n: int,
    chunk: int = 8,
) -> dict[str, dict]:  # fmt: skip
    """Exact-form objective (temperature 0, while-loop rollouts, the tuning horizon) of each
    named gains set on scenarios 0..n-1 of ``seed``: mean and 95 % CI of every term, per set.
    The same scenarios (and maps) serve every set."""
    from goflock_jax.metrics import mean_std_ci

    cfg = tuning_config(settings, exact=True)
    if not params_by_name:
        raise ValueError("evaluate_objective: name at least one gains set")
    for params in params_by_name.values():
        check_params(params, cfg)
    first = next(iter(params_by_name.values()))
    scen = build_scenarios(
        first, cfg, settings.scenario, n, seed, settings.n_agents, settings.physics_model
    )
    fn = jax.jit(
        lambda p, b: tune_objective.scenario_losses(
            p, cfg, settings.objective, b.worlds, b.keys, b.maps, "while", b.physics
        )
    )
    out = {}
    for name, params in params_by_name.items():
        per = []
        for start in range(0, n, chunk):
            idx = np.arange(start, min(start + chunk, n))
            pad = np.concatenate([idx, np.full(chunk - len(idx), idx[-1])])
            terms = fn(params, scen.take(pad))
            keep = len(idx)
            per.append(jax.tree_util.tree_map(lambda x, m=keep: np.asarray(x)[:m], terms))
        cat = {k: np.concatenate([getattr(t, k) for t in per]) for k in tune_objective.TERM_NAMES}
        out[name] = {k: mean_std_ci(v) for k, v in cat.items()}
    return out


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a rate k / n."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def compare_flights(summaries: dict[str, str | Path], baseline: str) -> dict:
    """Full-flight results of gains sets on the same held-out scenarios (``goflock run
    --params FILE --seed S`` summary.json files, controller goflock), against ``baseline``:
    success and collision counts with Wilson intervals, AV with its t interval, and the
    verdict of each set: AV higher (intervals disjoint), success not lower (the baseline's
    rate inside or below the set's interval), collisions not more (count)."""
    out = {}
    for name, path in summaries.items():
        row = json.loads(Path(path).read_text())["goflock"]
        n = row["n_runs"]
        k_succ, k_coll = round(row["success_rate"] * n), round(row["collision_rate"] * n)
        out[name] = {
            "runs": n, "successes": k_succ, "success_ci95": wilson_interval(k_succ, n),
            "collisions": k_coll, "collision_ci95": wilson_interval(k_coll, n),
            "AV": row["AV"], "CS": row["CS"], "D": row["D"], "time_to_goal": row["time_to_goal"],
            "min_obstacle": row["min_obstacle"], "min_interagent": row["min_interagent"],
        }  # fmt: skip
    base = out[baseline]
    for name, row in out.items():
        if name == baseline:
            continue
        row["beats_baseline"] = {
            "AV_higher": row["AV"]["ci95"][0] > base["AV"]["ci95"][1],
            "success_not_lower": row["success_ci95"][1] >= base["successes"] / base["runs"],
            "collisions_not_higher": row["collisions"] <= base["collisions"],
        }
        row["beats_baseline"]["all"] = all(row["beats_baseline"].values())
    return out


def write_log(log: list[dict], path: str | Path) -> None:
    if not log:
        return
    with Path(path).open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(log[0]))
        writer.writeheader()
        writer.writerows(log)


def log_path_for(out: str | Path) -> Path:
    """The per-step log next to a gains file: FILE.json → FILE.log.csv."""
    out = Path(out)
    return out.with_name(out.stem + ".log.csv")


def settings_dict(s: TuneSettings) -> dict:
    d = dataclasses.asdict(s)
    d["tuned"] = list(s.tuned)
    d["physics"] = dict(s.physics)
    d["config"] = {
        k: list(v) if isinstance(v, tuple) else dataclasses.asdict(v)
        if dataclasses.is_dataclass(v) else v
        for k, v in s.config
    }  # fmt: skip
    return d


def result_dict(result: TuneResult, extra: dict | None = None) -> dict:
    """The gains file: {"params": {...}, metadata...}; `params.load_params` reads it."""
    s = result.settings
    simulated_s = result.simulations * s.t_max
    return {
        "params": params_to_dict(result.params),
        "method": result.method,
        "tuned": list(s.tuned),
        "initial": params_to_dict(result.initial),
        "final_loss": result.log[-1]["loss"] if result.log else None,
        "wall_time_s": result.wall_time_s,
        "setup_time_s": result.setup_time_s,
        "simulations": result.simulations,
        "simulated_flight_s": simulated_s,
        "settings": settings_dict(s),
        "training_scenarios": {"scenario": s.scenario, "seed": s.seed, "runs": s.n_scenarios},
        "gradient_estimator": s.estimator.name if s.method == "grad" else None,
        "best_step": result.best_step,
        "validation": result.validation,
    } | (extra or {})


def save_result(result: TuneResult, out: str | Path, extra: dict | None = None) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result_dict(result, extra), indent=2) + "\n")
    write_log(result.log, log_path_for(out))
    return out


def grad_memory(n_scenarios: int = 64, t_max: float = 20.0, scenario: str = "pillars") -> dict:
    """Peak memory of one gradient of the objective over n_scenarios rollouts of t_max s:
    XLA's buffer assignment (compiled temp bytes) and the process's peak RSS after running it.
    Run it in a fresh process (``python -c "from goflock_jax.tune import grad_memory; ..."``)
    so the RSS is this computation's."""
    import resource

    s = TuneSettings(scenario=scenario, n_scenarios=n_scenarios, batch=n_scenarios, t_max=t_max)
    cfg = tuning_config(s)
    params = make_params()
    space = tune_objective.GainSpace(s.tuned)
    scen = build_scenarios(params, cfg, scenario, n_scenarios, s.seed)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

    def loss(z):
        p = space.to_params(z, params)
        return tune_objective.batch_objective(
            p, cfg, s.objective, scen.worlds, scen.keys, scen.maps, physics=scen.physics
        ).total

    z = space.from_params(params)
    fn = jax.jit(jax.value_and_grad(loss))
    compiled = fn.lower(z).compile()
    stats = compiled.memory_analysis()
    t0 = time.perf_counter()
    value, grad = jax.block_until_ready(compiled(z))
    return {
        "n_scenarios": n_scenarios, "t_max": t_max,
        "xla_temp_bytes": int(stats.temp_size_in_bytes) if stats else None,
        "peak_rss_bytes_before": int(rss_before) * 1024,
        "peak_rss_bytes": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024,
        "seconds": time.perf_counter() - t0, "loss": float(value),
        "grad_finite": bool(np.all(np.isfinite(np.asarray(grad)))),
    }  # fmt: skip


def read_log(path: str | Path) -> list[dict]:
    """A per-step log CSV (from `write_log`) as a list of dicts of floats."""
    with Path(path).open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def result_from_log(
    log_path: str | Path, settings: TuneSettings, initial: Params | None = None
) -> TuneResult:  # fmt: skip
    """The `TuneResult` of a run stopped before its last step, from its per-step log (written
    after every step): the best validated gains of the logged steps (the log's gains at that
    step are the ones validated), their validation figures (total, collision, progress) and
    the validation curve; wall time and simulations up to the last logged step."""
    log = read_log(log_path)
    initial = make_params() if initial is None else initial
    rows = [r for r in log if not math.isnan(r.get("val_loss", math.nan))]
    if not rows:
        raise ValueError(f"{log_path}: no validated step in the log")
    curve = [{"step": int(r["step"]), "total": r["val_loss"], "collision": r["val_collision"],
              "progress": r["val_progress"]} for r in rows]  # fmt: skip
    best = min(rows, key=lambda r: r["val_loss"])
    gains = {k: best[k] for k in params_to_dict(initial) if k in best}
    step = int(best["step"])
    validation = {"seed": settings.validation_seed, "runs": settings.n_val, "best_step": step,
                  "objective": curve[rows.index(best)], "curve": curve,
                  "stopped_after_step": int(log[-1]["step"])}  # fmt: skip
    return TuneResult(
        method=settings.method, params=make_params(**{**params_to_dict(initial), **gains}),
        initial=initial, log=log, wall_time_s=log[-1]["elapsed_s"], setup_time_s=None,
        simulations=int(log[-1]["simulations"]), settings=settings, best_step=step,
        validation=validation,
    )  # fmt: skip


def plot_logs(
    logs: dict[str, list[dict]], path: str | Path, gains=tune_objective.DEFAULT_TUNED,
    validations: dict[str, dict] | None = None,
) -> None:  # fmt: skip
    """Training curves (minibatch objective vs simulations used), the validation objective
    of each run (``validations[name]``: a gains file's "validation" entry, its curve of
    exact-form objectives on the fixed validation set) and the gain trajectories."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    validations = validations or {}
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for k, (name, log) in enumerate(logs.items()):
        sims = [r["simulations"] for r in log]
        axes[0].plot(sims, [r["loss"] for r in log], marker=".", lw=1, label=name)
        val = validations.get(name)
        if val:
            before = [0] + sims  # simulations spent before step k's validation
            xs = [before[min(c["step"], len(log))] for c in val["curve"]]
            ys = [c["total"] for c in val["curve"]]
            axes[1].plot(xs, ys, marker="o", lw=1.2, color=f"C{k}", label=name)
            best = [c["step"] for c in val["curve"]].index(val["best_step"])
            axes[1].plot(xs[best], ys[best], "*", ms=14, color=f"C{k}")
        style = ("-", "--", ":")[k % 3]
        for j, g in enumerate(gains):
            ratio = [r[g] / log[0][g] for r in log]
            label = g if k == 0 else None
            axes[2].plot(sims, ratio, lw=1.2, ls=style, color=f"C{j}", label=label)
    axes[0].set_xlabel("simulations")
    axes[0].set_ylabel("training minibatch objective")
    axes[0].legend()
    axes[1].set_xlabel("simulations")
    axes[1].set_ylabel("validation objective (exact form)")
    axes[1].set_title("star: the kept (best validated) gains", fontsize=8)
    axes[1].legend()
    axes[2].set_xlabel("simulations")
    axes[2].set_ylabel("gain / initial gain")
    axes[2].set_title("line style: run (as on the left)", fontsize=8)
    axes[2].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_runs(files, path: str | Path) -> None:
    """`plot_logs` of gains files (their FILE.log.csv next to them), named by method:
    ``python -c "from goflock_jax import tune; tune.plot_runs(['docs/tuned/pillars-grad.json',
    'docs/tuned/pillars-cmaes.json'], 'docs/tuning/curves.png')"``."""
    logs, vals, gains = {}, {}, None
    for f in files:
        data = json.loads(Path(f).read_text())
        name = data["method"] + (f" ({data['gradient_estimator']})"
                                 if data.get("gradient_estimator") else "")  # fmt: skip
        logs[name] = read_log(log_path_for(f))
        vals[name] = data.get("validation")
        gains = gains or tuple(data["tuned"])
    plot_logs(logs, path, gains, vals)
