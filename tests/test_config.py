"""Config's groups: one way to build and change it (dotted and bare names, TOML tables, older
flat study.json files), and clear errors for names that are ambiguous, unknown or Physics'."""

import dataclasses
import json

import pytest

from goflock_jax import experiment, replay, settings
from goflock_jax.params import (
    CONFIG_GROUPS,
    BaselineConfig,
    Config,
    DepthConfig,
    PlannerConfig,
    ReadingsConfig,
    make_config,
    resolve_config_name,
    validate_config,
    with_settings,
)
from goflock_jax.raycast_depth import Camera


def test_bare_and_dotted_names_build_the_grouped_config():
    grouped = Config(
        t_max=5.0,
        planner=PlannerConfig(grid_shape=(8, 8, 4), warm_start=False),
        depth=DepthConfig(heading="goal"),
        baselines=BaselineConfig(baseline_eq5=False),
        readings=ReadingsConfig(eq5_gate="either"),
        camera=Camera(width=96),
    )
    bare = make_config(
        t_max=5.0, grid_shape=(8, 8, 4), warm_start=False, heading="goal", baseline_eq5=False,
        eq5_gate="either", **{"camera.width": 96},
    )  # fmt: skip
    dotted = make_config({
        "t_max": "5", "planner.grid_shape": "8,8,4", "planner.warm_start": "false",
        "depth.heading": "goal", "baselines.baseline_eq5": "off",
        "readings.eq5_gate": "either", "camera.width": "96",
    })  # fmt: skip
    assert bare == grouped and dotted == grouped
    assert hash(bare) == hash(grouped)  # a jit static argument
    assert make_config(grid_shape=(8, 8, 4)) == Config(planner=PlannerConfig(grid_shape=(8, 8, 4)))


def test_with_settings_changes_only_what_it_names():
    base = make_config(grid_shape=(8, 8, 4), grid_cell=1.0, controller="baseline")
    cfg = with_settings(base, path_steps=12)
    assert cfg.planner == PlannerConfig(grid_shape=(8, 8, 4), grid_cell=1.0, path_steps=12)
    assert cfg.controller == "baseline" and cfg.depth == base.depth
    # a whole group may be given as a table (a TOML table, a study.json group) or an instance
    assert with_settings(base, planner={"path_steps": 12}) == cfg
    assert with_settings(base, planner=cfg.planner) == cfg


def test_every_group_field_has_one_canonical_name():
    for group, cls in CONFIG_GROUPS.items():
        for f in dataclasses.fields(cls):
            assert resolve_config_name(f"{group}.{f.name}") == (group, f.name)
            if group != "camera":  # the camera keeps its dotted names
                assert resolve_config_name(f.name) == (group, f.name)
    assert resolve_config_name("nav_hz") == (None, "nav_hz")


def test_bad_names_say_where_to_look():
    with pytest.raises(ValueError, match=r"drone_radius is a field of .*Physics"):
        make_config(drone_radius=0.1)
    with pytest.raises(ValueError, match="collision_response"):
        make_config(stop_on_collision=False)
    with pytest.raises(ValueError, match=r"unknown field 'gird_shape'.*planner\.grid_shape"):
        make_config(gird_shape=(8, 8, 4))
    with pytest.raises(ValueError, match=r"unknown field planner\.width.*PlannerConfig fields"):
        make_config(**{"planner.width": 3})
    with pytest.raises(ValueError, match="not a group of settings"):
        make_config(**{"grid.cell": 1.0})
    with pytest.raises(ValueError, match="is a group of settings"):
        make_config(planner=3)
    # the generated constructor points at make_config for a bare group field
    with pytest.raises(ValueError, match=r"Config.grid_shape lives in Config.planner.grid_shape"):
        Config(grid_shape=(8, 8, 4))
    with pytest.raises(ValueError, match=r"Config.planner.path_steps: cannot read"):
        make_config(path_steps="4.5")
    with pytest.raises(ValueError, match=r"Config.planner.grid_shape: cannot read"):
        make_config(grid_shape=(8.5, 8, 4))  # never rounded
    with pytest.raises(ValueError, match=r"Config.depth.recenter_margin: cannot read True"):
        make_config(recenter_margin=True)


def test_ambiguous_bare_name(monkeypatch):
    # no two groups share a field today; a group added with one must be asked for dotted
    @dataclasses.dataclass(frozen=True)
    class Other:
        grid_cell: float = 1.0

    monkeypatch.setitem(CONFIG_GROUPS, "other", Other)
    monkeypatch.setattr("goflock_jax.params._BARE_GROUPS", ("planner", "other"))
    with pytest.raises(ValueError, match=r"grid_cell is ambiguous.*planner\.grid_cell"):
        resolve_config_name("grid_cell")


def test_validation_names_the_dotted_field():
    with pytest.raises(ValueError, match=r"Config\.planner\.grid_shape = \(8, 8\)"):
        validate_config(make_config(grid_shape=(8, 8)))
    with pytest.raises(ValueError, match=r"Config\.depth\.heading = 'up'"):
        validate_config(make_config(heading="up"))
    with pytest.raises(ValueError, match=r"Config\.readings\.eq5_gate = 'both'"):
        validate_config(make_config(eq5_gate="both"))
    with pytest.raises(ValueError, match=r"Config\.baselines\.baseline_eq5"):
        validate_config(Config(baselines=BaselineConfig(baseline_eq5="yes")))


def test_toml_tables_and_flat_names(tmp_path):
    toml = tmp_path / "c.toml"
    toml.write_text(
        "t_max = 5.0\neq5_gate = 'either'\n"
        "[params]\ntau = 2.0\n"
        "[physics]\ndrone_radius = 0.1\n"
        "[config]\nnav_hz = 30.0\nmap_shape = [24, 24, 8]\n"
        "[config.planner]\ngrid_shape = [8, 8, 4]\nwarm_start = false\n"
        "[config.camera]\nwidth = 96\n"
    )
    params, physics, config = settings.split_settings(settings.read_toml(str(toml)))
    assert params == {"tau": 2.0} and physics == {"drone_radius": 0.1}
    assert make_config(config) == Config(
        t_max=5.0, nav_hz=30.0, camera=Camera(width=96),
        planner=PlannerConfig(grid_shape=(8, 8, 4), warm_start=False),
        depth=DepthConfig(map_shape=(24, 24, 8)), readings=ReadingsConfig(eq5_gate="either"),
    )  # fmt: skip
    # --set: a Physics field goes to Physics, Params to Params, the rest canonical
    p, ph, c = settings.split_settings(
        settings.parse_set(["phi_max=2", "max_accel=5", "grid_cell=1"])
    )
    assert (p, ph, c) == ({"phi_max": "2"}, {"max_accel": "5"}, {"planner.grid_cell": 1.0})


# An older study.json recorded the config flat (fields written out by hand, as it did).
FLAT = {
    "n_neighbours": 2, "controller": "goflock", "perception": "depth", "dynamics": "point",
    "nav_hz": 30.0, "perception_hz": 5.0, "t_max": 5.0, "goal_radius": 3.0,
    "collision_radius": 0.3, "collision_response": "stop", "grid_cell": 1.0,
    "grid_shape": [24, 16, 6], "wavefront_rounds": 24, "path_steps": 24, "segment_samples": 32,
    "physics_hz": 300.0, "smooth_temperature": 0.0, "scenario_loop": "auto",
    "camera": {"fov_h": 87.0, "fov_v": 58.0, "width": 16, "height": 12, "near": 0.2,
               "far": 10.0, "depth_noise_std0": 0.0, "depth_noise_quadratic": 0.0,
               "dropout_prob": 0.0, "max_primitives": None},
    "map_shape": [16, 16, 6], "drone_visibility": "masked", "heading": "goal",
    "recenter_margin": 3, "warm_start": False, "inflate_max_cells": 3, "baseline_eq5": False,
    "eq5_gate": "either", "eq5_sides": "obstacle-ward", "eq1_scaling": "axis",
    "start_formation": "cluster3d", "pillars_layout": "lattice", "kernels": "xla",
}  # fmt: skip
FLAT_AS_GROUPS = Config(
    n_neighbours=2, perception="depth", t_max=5.0, kernels="xla",
    camera=Camera(width=16, height=12, max_primitives=None),
    planner=PlannerConfig(grid_cell=1.0, grid_shape=(24, 16, 6), path_steps=24,
                          warm_start=False, inflate_max_cells=3),
    depth=DepthConfig(map_shape=(16, 16, 6), drone_visibility="masked", heading="goal",
                      recenter_margin=3),
    baselines=BaselineConfig(baseline_eq5=False),
    readings=ReadingsConfig(eq5_gate="either", eq5_sides="obstacle-ward", eq1_scaling="axis",
                            start_formation="cluster3d", pillars_layout="lattice"),
)  # fmt: skip


def test_older_flat_study_json_reads_back_grouped():
    assert replay.config_from_dict(FLAT) == FLAT_AS_GROUPS
    grouped = json.loads(json.dumps(dataclasses.asdict(FLAT_AS_GROUPS)))
    assert set(grouped) >= {"planner", "depth", "baselines", "readings", "camera"}
    assert replay.config_from_dict(grouped) == FLAT_AS_GROUPS
    with pytest.raises(ValueError, match=r"study.json config: unknown field 'gird_shape'"):
        replay.config_from_dict({**FLAT, "gird_shape": [1, 1, 1]})


def test_resume_accepts_an_older_flat_study_json():
    """--resume compares the study it is given with study.json: a flat config there is the
    same study as today's grouped one; a changed field is not."""
    description = {"runs": 4, "seed": 0, "config": dataclasses.asdict(FLAT_AS_GROUPS)}
    new = json.loads(json.dumps(description))
    old = {"runs": 2, "seed": 0, "config": FLAT}
    assert experiment.resume_key(old) == experiment.resume_key(new)
    changed = {**old, "config": {**FLAT, "path_steps": 25}}
    assert experiment.resume_key(changed) != experiment.resume_key(new)
    other_kernels = {**old, "config": {**FLAT, "kernels": "native"}}
    assert experiment.resume_key(other_kernels) == experiment.resume_key(new)
    # older still: the physical model inside the flat config
    physics = {"drone_radius": 0.15, "max_accel": 6.0}
    with_physics = {**new, "physics": physics}
    older = {**old, "config": {**FLAT, **physics}}
    assert experiment.resume_key(older) == experiment.resume_key(with_physics)
    assert experiment.resume_key({**older, "config": {**FLAT, "drone_radius": 0.2}}) != (
        experiment.resume_key(with_physics)
    )
