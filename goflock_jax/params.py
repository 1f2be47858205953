"""Gains (`Params`, traced) and run configuration (`Config`, static), with validation.

Every user-facing entry point validates here, before anything is compiled: a bad value raises a
``ValueError`` that names the field and its allowed range. Nothing is clipped silently.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from goflock_jax.physics import PHYSICS_DEFAULTS
from goflock_jax.raycast_depth import Camera
from goflock_jax.types import PARAM_DEFAULTS, Params

CONTROLLERS = (
    "goflock",
    # baseline controllers (goflock_jax.controllers)
    "baseline", "mcguire", "ablation-1", "ablation-2", "ablation-3", "olfati-saber",
    "vasarhelyi",  # Vásárhelyi et al. (2018), goflock_jax.vasarhelyi
)  # fmt: skip
PERCEPTIONS = ("known", "depth")
DYNAMICS = ("point", "quadrotor", "mjx")
COLLISION_RESPONSES = ("stop", "pass", "contact")
KERNELS = ("auto", "native", "xla")


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """The known-map planner's grid and loops (goflock_jax.grid_astar, occupancy).

    grid_cell           planner voxel edge (m); also the depth maps' voxel edge
    grid_shape          planner grid (X, Y, Z) cells; the known map covers the world's bounds
    wavefront_rounds    cap on wavefront sweep rounds (flagged when hit)
    path_steps          cells followed down the distance field when choosing w1
    segment_samples     samples along agent→w1 when locating w3
    inflate_max_cells   static bound of the traced inflation radius δ (cells)
    warm_start          start the wavefront from the last field when that stays exact
    """

    grid_cell: float = 0.5
    grid_shape: tuple[int, int, int] = (112, 64, 12)
    wavefront_rounds: int = 24
    path_steps: int = 64
    segment_samples: int = 32
    inflate_max_cells: int = 2
    warm_start: bool = True


@dataclasses.dataclass(frozen=True)
class DepthConfig:
    """Depth perception's per-drone voxel map (goflock_jax.depth_perception).

    map_shape           each drone's voxel window (X, Y, Z) cells, recentred on the drone
    drone_visibility    other drones in the image: invisible | visible | masked
    heading             camera yaw rule: velocity (smoothed, toward w1 when slow) | goal
    recenter_margin     the window moves when the drone is more cells than this off centre
    """

    map_shape: tuple[int, int, int] = (40, 40, 16)
    drone_visibility: str = "invisible"
    heading: str = "velocity"
    recenter_margin: int = 4


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """The reference controllers (goflock_jax.controllers).

    baseline_eq5        baseline/mcguire: apply eq. 5 along p̂(i-w2), the only obstacle
                        direction left without w3/w4 ("the baseline follows eqs. 1-5"; off:
                        eq. 5 dropped with w3/w4, and every baseline flight collides)
    """

    baseline_eq5: bool = True


@dataclasses.dataclass(frozen=True)
class ReadingsConfig:
    """Readings of choices the paper leaves open (see apf.py and scenarios.py).

    eq5_gate            eq. 5 is on while |p_{i-w2}| < σs (obstacle, the text) | while
                        min(|p_{w4-w3}|, |p_{i-w2}|) < σs (either)
    eq5_sides           eq. 5 removes the whole component along p̂(w4-w3) (both, the
                        equation) | only the part pointing toward the obstacle (obstacle-ward)
    eq1_scaling         eq. 1's scaling to φmax: norm clamp (norm) | per-axis clip (axis)
    start_formation     generated scenarios' start: planar 3x3-style lattice (planar) | a 3D
                        body-centred-cubic cluster (cluster3d), see scenarios.start_cluster
    pillars_layout      Experiment 2's field: random (Poisson-disk, scenarios.pillars) | lattice
                        (the earlier jittered hexagonal lattice)
    """

    eq5_gate: str = "obstacle"
    eq5_sides: str = "both"
    eq1_scaling: str = "norm"
    start_formation: str = "planar"
    pillars_layout: str = "random"


@dataclasses.dataclass(frozen=True)
class Config:
    """Static configuration: counts, shapes, rates and variant names (hashable; changing a
    field recompiles), grouped by what they are. The continuous physical and sensor constants
    (time constant, acceleration and yaw-rate limits, noise levels, drone radius, heading and
    siphon gains) are the traced `goflock_jax.physics.Physics`; docs/config.md lists every
    field. Build and change it with `make_config` / `with_settings`, which take dotted names
    (``planner.grid_shape``) and bare field names of the groups (``grid_shape``).

    n_neighbours        |N^nbr|, neighbours each agent reacts to (paper: 3)
    controller          velocity-command law, one of CONTROLLERS
    perception          where the Percept comes from, one of PERCEPTIONS
    dynamics            drone model, one of DYNAMICS
    kernels             the planner's loops and the tick's neighbour selection: native (C++
                        kernels, CPU only) | xla (pure JAX) |
                        auto (native where they load on the CPU backend, else xla); the same
                        numbers either way; a study or tuning run resolves it once
                        (native.resolve, recorded in study.json)
    nav_hz              navigation (APF + dynamics) rate (paper: 30 Hz)
    perception_hz       Percept refresh rate (paper: 5 Hz); must divide nav_hz
    physics_hz          quadrotor/mjx: physics and inner-controller rate; nav_hz must divide it
    t_max               episode time limit (s)
    goal_radius         an agent has arrived within this distance of g (paper: 3 m)
    collision_radius    an obstacle or another drone's centre within this distance of a drone's
                        centre is a collision (paper: 0.30 m)
    collision_response  what a collision does, one of COLLISION_RESPONSES: stop (the episode
                        ends at the first one) | pass (counted, the flight goes on, drones fly
                        through obstacles) | contact (counted, the flight goes on, each drone
                        is a sphere of Physics.drone_radius that cannot enter an obstacle and
                        slides along its surface: goflock_jax.contact, MuJoCo contacts under
                        mjx; a touch is a collision, so drone_radius < collision_radius)
    scenario_loop       how a batch of scenarios is evaluated: vmap (all at once) | map (one
                        after another: each scenario's voxel maps stay in cache and it stops
                        when it ends, 1.1-1.5x faster for depth) | groups (vmapped groups of 16,
                        one after another) | auto (on the CPU: map for depth perception, groups
                        for the known map; vmap on a GPU/TPU). Trajectories are the same bit
                        for bit.
    smooth_temperature  APF smooth-surrogate temperature (0 = the paper's exact form; >0 only
                        while tuning, see apf.py)
    comm_model          how the drones' states reach each other, one of COMM_MODELS: ideal
                        (every tick, exact: the shared table) | radio (goflock_jax.comm: the
                        broadcast rate, delay and loss of Physics) | auto (radio unless the
                        concrete Physics' link is ideal; the same numbers either way there)
    comm_buffer_ticks   radio: ring buffer capacity; the largest delay is comm_buffer_ticks - 1
                        ticks (16: 0.5 s at 30 Hz)
    noise_draws         which per-tick random draws a rollout makes, one of NOISE_DRAWS: auto
                        (those whose std, Physics' pos_noise_std / vel_noise_std / gust_std,
                        is not a concrete scalar 0; all of them under traced or per-scenario
                        Physics) | none | a "+"-joined list of pos, vel, gust. A std of 0
                        draws exactly nothing, so the numbers are the same either way
    camera              depth camera (raycast_depth.Camera; default D435-like 64 x 48)
    planner             PlannerConfig: the planner's grid and loops
    depth               DepthConfig: depth perception's voxel maps
    baselines           BaselineConfig: the reference controllers
    readings            ReadingsConfig: readings of choices the paper leaves open
    """

    n_neighbours: int = 3
    controller: str = "goflock"
    perception: str = "known"
    dynamics: str = "point"
    kernels: str = "auto"
    nav_hz: float = 30.0
    perception_hz: float = 5.0
    physics_hz: float = 300.0
    t_max: float = 90.0
    goal_radius: float = 3.0
    collision_radius: float = 0.30
    collision_response: str = "stop"
    scenario_loop: str = "auto"
    smooth_temperature: float = 0.0
    comm_model: str = "auto"
    comm_buffer_ticks: int = 16
    noise_draws: str = "auto"
    camera: Camera = Camera()
    planner: PlannerConfig = PlannerConfig()
    depth: DepthConfig = DepthConfig()
    baselines: BaselineConfig = BaselineConfig()
    readings: ReadingsConfig = ReadingsConfig()

    @property
    def dt(self) -> float:
        return 1.0 / self.nav_hz

    @property
    def perception_period(self) -> int:
        """Navigation ticks between Percept refreshes."""
        return int(round(self.nav_hz / self.perception_hz))

    @property
    def n_ticks(self) -> int:
        return int(math.ceil(self.t_max * self.nav_hz))


# Config's groups of settings, by field name. A bare name given to make_config/with_settings
# resolves to its group when exactly one group has it (the camera keeps its dotted names).
CONFIG_GROUPS = {
    "camera": Camera, "planner": PlannerConfig, "depth": DepthConfig,
    "baselines": BaselineConfig, "readings": ReadingsConfig,
}  # fmt: skip
_BARE_GROUPS = ("planner", "depth", "baselines", "readings")


# Removed Config fields → what replaces them (Config(...), make_config, with_settings and --set
# say so).
REMOVED_CONFIG_FIELDS = {
    "stop_on_collision": "Config.stop_on_collision was replaced by Config.collision_response, "
    f"one of {list(COLLISION_RESPONSES)} (stop_on_collision = true is 'stop', false is 'pass')",
}
_generated_config_init = Config.__init__


def physics_field_message(name: str) -> str:
    """What to say when a Physics field is given to Config."""
    return (
        f"{name} is a field of the traced physical model Physics, not of Config: "
        f"make_physics({name}=...) and pass physics= to the rollout or Study (--set {name}=... "
        "and the [physics] table of --config files do this)"
    )


@functools.wraps(_generated_config_init)
def _config_init(self, *args, **kwargs):
    for name in kwargs.keys() - {f.name for f in dataclasses.fields(Config)}:
        group, field = resolve_config_name(name)  # raises for removed, Physics, unknown names
        raise ValueError(
            f"Config.{name} lives in Config.{group}.{field}: build with "
            f"make_config({name}=...) or change with with_settings(cfg, {name}=...)"
        )
    _generated_config_init(self, *args, **kwargs)


Config.__init__ = _config_init


# (field, lower, upper, lower_inclusive) for every gain; upper may be inf.
_PARAM_RANGES = {
    "phi_n": (0.0, math.inf, True),
    "phi_g": (0.0, math.inf, False),
    "phi_o": (0.0, math.inf, True),
    "tau": (0.0, math.inf, False),
    "sigma_s": (0.0, math.inf, False),
    "beta": (0.0, math.inf, True),
    "phi_max": (0.0, math.inf, False),
    "delta": (0.0, math.inf, True),
}


def _range_text(lo, hi, inclusive):
    left = "[" if inclusive else "("
    return f"{left}{lo}, {'inf' if math.isinf(hi) else hi})"


def validate_params(params: Params) -> Params:
    """Raise ``ValueError`` naming the first out-of-range gain (scalar or batched leaves)."""
    for name, (lo, hi, inclusive) in _PARAM_RANGES.items():
        value = np.asarray(getattr(params, name), dtype=np.float64)
        ok_lo = value >= lo if inclusive else value > lo
        if not np.all(np.isfinite(value)) or not np.all(ok_lo) or not np.all(value < hi):
            raise ValueError(
                f"Params.{name} = {value.tolist()} is outside the allowed range "
                f"{_range_text(lo, hi, inclusive)} (finite)"
            )
    beta, tau = np.asarray(params.beta), np.asarray(params.tau)
    if np.any(beta >= tau):
        raise ValueError(f"Params.beta = {beta.tolist()} must be smaller than tau = {tau.tolist()}")
    return params


def make_params(**overrides) -> Params:
    """Paper defaults (appendix) with ``overrides``; validated, leaves are float32 scalars."""
    unknown = set(overrides) - set(PARAM_DEFAULTS)
    if unknown:
        raise ValueError(
            f"unknown Params field(s) {sorted(unknown)}; known: {list(PARAM_DEFAULTS)}"
        )
    values = {**PARAM_DEFAULTS, **overrides}
    for name, value in values.items():
        try:
            values[name] = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"Params.{name} must be a number, got {value!r}") from None
    params = Params(**{k: jnp.float32(v) for k, v in values.items()})
    return validate_params(params)


def params_to_dict(params: Params) -> dict[str, float]:
    return {f.name: float(getattr(params, f.name)) for f in dataclasses.fields(Params)}


def save_params(params: Params, path: str | Path) -> None:
    """Write a gains file (JSON object field → value) that ``load_params`` reads."""
    Path(path).write_text(json.dumps(params_to_dict(params), indent=2) + "\n")


def load_params(path: str | Path) -> Params:
    """Read a gains file: a JSON object of Params fields; missing fields take paper defaults.

    A file written by ``goflock tune`` may also carry a "params" sub-object and other metadata.
    """
    data = json.loads(Path(path).read_text())
    if isinstance(data, dict) and isinstance(data.get("params"), dict):
        data = data["params"]
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a gains file must hold a JSON object of Params fields")
    return make_params(**data)


SCENARIO_LOOPS = ("auto", "vmap", "map", "groups")
COMM_MODELS = ("auto", "ideal", "radio")
# which per-tick noise a rollout draws (pos: pose noise, vel: tracking noise, gust: the gust's
# kick); "auto" is resolved from the Physics by `dynamics.resolve_noise`
NOISE_DRAWS = ("auto", "none", "pos", "vel", "gust", "pos+vel", "pos+gust", "vel+gust",
               "pos+vel+gust")  # fmt: skip
_CONFIG_CHOICES = {
    "controller": CONTROLLERS, "perception": PERCEPTIONS, "dynamics": DYNAMICS,
    "scenario_loop": SCENARIO_LOOPS, "collision_response": COLLISION_RESPONSES,
    "kernels": KERNELS, "comm_model": COMM_MODELS, "noise_draws": NOISE_DRAWS,
}  # fmt: skip

READING_CHOICES = {
    "eq5_gate": ("obstacle", "either"),
    "eq5_sides": ("both", "obstacle-ward"),
    "eq1_scaling": ("norm", "axis"),
    "start_formation": ("planar", "cluster3d"),
    "pillars_layout": ("random", "lattice"),
}


def _setting(cfg: Config, name: str):
    """Config's value of a canonical (possibly dotted) name."""
    value = cfg
    for part in name.split("."):
        value = getattr(value, part)
    return value


def validate_config(cfg: Config, n_agents: int | None = None) -> Config:
    """Raise ``ValueError`` naming the first invalid Config field (dotted for the groups)."""
    for name, choices in _CONFIG_CHOICES.items():
        if getattr(cfg, name) not in choices:
            raise ValueError(f"Config.{name} = {getattr(cfg, name)!r}; allowed: {list(choices)}")
    positive = ["nav_hz", "perception_hz", "t_max", "goal_radius", "planner.grid_cell"]
    for name in positive + ["physics_hz"]:
        value = _setting(cfg, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueError(f"Config.{name} = {value!r} must be a finite number in (0, inf)")
    for name in ["collision_radius", "smooth_temperature"]:
        value = getattr(cfg, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
            raise ValueError(f"Config.{name} = {value!r} must be a finite number in [0, inf)")
    for group, expected in CONFIG_GROUPS.items():
        if not isinstance(getattr(cfg, group), expected):
            raise ValueError(
                f"Config.{group} = {getattr(cfg, group)!r} must be a {expected.__name__}"
            )
    # baseline controllers
    if not isinstance(cfg.baselines.baseline_eq5, bool):
        raise ValueError(
            f"Config.baselines.baseline_eq5 = {cfg.baselines.baseline_eq5!r} must be true or false"
        )
    for name, choices in READING_CHOICES.items():
        if getattr(cfg.readings, name) not in choices:
            raise ValueError(
                f"Config.readings.{name} = {getattr(cfg.readings, name)!r}; "
                f"allowed: {list(choices)}"
            )
    planner = cfg.planner
    for name in ["wavefront_rounds", "path_steps", "segment_samples"]:
        value = getattr(planner, name)
        if not (isinstance(value, int) and value >= 1):
            raise ValueError(f"Config.planner.{name} = {value!r} must be an integer in [1, inf)")
    shape = planner.grid_shape
    if len(shape) != 3 or not all(isinstance(n, int) and n >= 2 for n in shape):
        raise ValueError(f"Config.planner.grid_shape = {shape!r} must be 3 integers >= 2")
    ratio = cfg.nav_hz / cfg.perception_hz
    if cfg.perception_hz > cfg.nav_hz or abs(ratio - round(ratio)) > 1e-6:
        raise ValueError(
            f"Config.perception_hz = {cfg.perception_hz} must divide nav_hz = {cfg.nav_hz} "
            "(allowed: nav_hz / k for an integer k >= 1)"
        )
    substeps = cfg.physics_hz / cfg.nav_hz
    if cfg.dynamics != "point" and (substeps < 1 or abs(substeps - round(substeps)) > 1e-6):
        raise ValueError(
            f"Config.physics_hz = {cfg.physics_hz} must be a whole multiple of nav_hz = "
            f"{cfg.nav_hz} (allowed: k * nav_hz for an integer k >= 1)"
        )
    if not isinstance(cfg.n_neighbours, int) or cfg.n_neighbours < 0:
        raise ValueError(f"Config.n_neighbours = {cfg.n_neighbours!r} must be an integer >= 0")
    if n_agents is not None and cfg.n_neighbours >= n_agents:
        raise ValueError(
            f"Config.n_neighbours = {cfg.n_neighbours} must be in [0, {n_agents - 1}] "
            f"for {n_agents} agents (|N| < M)"
        )
    # depth perception
    depth = cfg.depth
    if len(depth.map_shape) != 3 or not all(isinstance(n, int) and n >= 4 for n in depth.map_shape):
        raise ValueError(f"Config.depth.map_shape = {depth.map_shape!r} must be 3 integers >= 4")
    for name, choices in (("drone_visibility", ("invisible", "visible", "masked")),
                          ("heading", ("velocity", "goal"))):  # fmt: skip
        if getattr(depth, name) not in choices:
            raise ValueError(
                f"Config.depth.{name} = {getattr(depth, name)!r}; allowed: {list(choices)}"
            )
    # (drone_radius < collision_radius under contact: physics.validate_physics with the cfg)
    value = cfg.comm_buffer_ticks
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        raise ValueError(f"Config.comm_buffer_ticks = {value!r} must be an integer in [1, inf)")
    for name in ("depth.recenter_margin", "planner.inflate_max_cells"):
        value = _setting(cfg, name)
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
            raise ValueError(f"Config.{name} = {value!r} must be an integer in [0, inf)")
    if cfg.dynamics != "point":  # the rigid-body drones need MuJoCo (a clear MissingExtra)
        from goflock_jax.extras import require

        require("mujoco.mjx", "mjx")
    return cfg


def config_field_names() -> list[str]:
    """Every settable Config name, dotted for the groups (``planner.grid_shape``)."""
    names = []
    for f in dataclasses.fields(Config):
        if f.name in CONFIG_GROUPS:
            names += [f"{f.name}.{g.name}" for g in dataclasses.fields(CONFIG_GROUPS[f.name])]
        else:
            names.append(f.name)
    return names


def _unknown_config_name(name: str) -> ValueError:
    return ValueError(
        f"unknown field {name!r}; Params fields: {list(PARAM_DEFAULTS)}; Physics fields: "
        f"{list(PHYSICS_DEFAULTS)}; Config fields: {config_field_names()}"
    )


def resolve_config_name(name: str) -> tuple[str | None, str]:
    """(group, field) of a Config setting: ``planner.grid_shape`` → ("planner", "grid_shape");
    a bare group field ``grid_shape`` → the same when exactly one group has it; a top-level
    field → (None, name). Removed, Physics and unknown names raise ``ValueError``."""
    top = {f.name for f in dataclasses.fields(Config)} - CONFIG_GROUPS.keys()
    head, dot, sub = name.partition(".")
    if dot:
        if head not in CONFIG_GROUPS:
            raise ValueError(
                f"{name}: Config.{head} is not a group of settings ({list(CONFIG_GROUPS)})"
            )
        fields = [f.name for f in dataclasses.fields(CONFIG_GROUPS[head])]
        if sub not in fields:
            raise ValueError(
                f"unknown field {name}; {CONFIG_GROUPS[head].__name__} fields: {fields}"
            )
        return head, sub
    if name in top:
        return None, name
    if name in REMOVED_CONFIG_FIELDS:
        raise ValueError(REMOVED_CONFIG_FIELDS[name])
    if name in PHYSICS_DEFAULTS:
        raise ValueError(physics_field_message(name))
    owners = [
        g for g in _BARE_GROUPS if name in {f.name for f in dataclasses.fields(CONFIG_GROUPS[g])}
    ]
    if len(owners) > 1:
        choices = [f"{g}.{name}" for g in owners]
        raise ValueError(f"{name} is ambiguous: say which group ({choices})")
    if not owners:
        raise _unknown_config_name(name)
    return owners[0], name


def config_settings(settings: dict) -> dict:
    """Config settings by canonical name (top-level fields bare, group fields dotted:
    ``planner.grid_shape``), each value parsed as its field's type (``--set`` text, TOML or
    JSON values). Names are dotted, bare (resolved by `resolve_config_name`) or a group with a
    table of its fields (``[config.planner]``, a study.json group) or a group instance."""
    out = {}
    for name, value in settings.items():
        if name in CONFIG_GROUPS:
            if isinstance(value, CONFIG_GROUPS[name]):
                out[name] = value
                continue
            if not isinstance(value, dict):
                sub = [f.name for f in dataclasses.fields(CONFIG_GROUPS[name])]
                raise ValueError(
                    f"Config.{name} is a group of settings: set its fields as "
                    f"{name}.FIELD=VALUE (fields: {sub})"
                )
            out.update(config_settings({f"{name}.{k}": v for k, v in value.items()}))
            continue
        group, field = resolve_config_name(name)
        owner = Config if group is None else CONFIG_GROUPS[group]
        spec = {f.name: f for f in dataclasses.fields(owner)}[field]
        key = field if group is None else f"{group}.{field}"
        out[key] = _coerce(f"Config.{key}", spec, value)
    return out


def with_settings(cfg: Config, settings: dict | None = None, /, **more) -> Config:
    """``cfg`` with the given settings (names and values as `config_settings` reads them);
    a group's own checks (e.g. Camera's) run. Not validated: see `validate_config`."""
    values = config_settings({**(settings or {}), **more})
    top = {k: v for k, v in values.items() if "." not in k}
    for group in CONFIG_GROUPS:
        prefix = f"{group}."
        sub = {k[len(prefix) :]: v for k, v in values.items() if k.startswith(prefix)}
        if sub:
            top[group] = dataclasses.replace(top.get(group, getattr(cfg, group)), **sub)
    return dataclasses.replace(cfg, **top)


def make_config(settings: dict | None = None, /, **more) -> Config:
    """The default Config with the given settings (`with_settings`)."""
    return with_settings(Config(), settings, **more)


def _coerce(label: str, field: dataclasses.Field, text):
    default = field.default
    try:
        if "None" in str(field.type) and str(text).lower() == "none":
            return None
        if isinstance(default, bool):
            if isinstance(text, bool):
                return text
            if str(text).lower() in ("1", "true", "yes", "on"):
                return True
            if str(text).lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if isinstance(text, bool):  # true/false is not a number (nor a name)
            raise ValueError
        if isinstance(default, int):
            value = float(text)
            if value != int(value):
                raise ValueError
            return int(value)
        if isinstance(default, float):
            return float(text)
        if isinstance(default, tuple):
            parts = text if isinstance(text, list | tuple) else str(text).split(",")
            values = [float(p) for p in parts]
            if any(v != int(v) for v in values):  # never round a cell count
                raise ValueError
            return tuple(int(v) for v in values)
        return str(text)
    except (TypeError, ValueError):
        raise ValueError(f"{label}: cannot read {text!r} as {type(default).__name__}") from None
