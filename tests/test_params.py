"""Validation of gains and configuration: clear errors naming the field and range."""

import json

import numpy as np
import pytest

from goflock_jax.params import (
    Config,
    config_settings,
    load_params,
    make_config,
    make_params,
    save_params,
    validate_config,
)


def test_defaults_are_the_papers():
    p = make_params()
    expected = dict(phi_n=6, phi_g=6, phi_o=12, tau=3, sigma_s=1.5, phi_max=2, delta=0.5)
    for name, value in expected.items():
        assert float(getattr(p, name)) == value
    assert Config().n_neighbours == 3


@pytest.mark.parametrize(
    "field,value,pattern",
    [
        ("phi_n", -1.0, r"Params.phi_n.*\[0.0, inf\)"),
        ("phi_o", float("nan"), r"Params.phi_o"),
        ("tau", 0.0, r"Params.tau.*\(0.0, inf\)"),
        ("phi_max", float("inf"), r"Params.phi_max"),
        ("beta", 5.0, r"beta.*smaller than tau"),
    ],
)
def test_bad_gains_name_the_field(field, value, pattern):
    with pytest.raises(ValueError, match=pattern):
        make_params(**{field: value})


def test_unknown_gain():
    with pytest.raises(ValueError, match="unknown Params field"):
        make_params(phi_x=1.0)


def test_config_checks():
    with pytest.raises(ValueError, match=r"n_neighbours = 3 must be in \[0, 2\]"):
        validate_config(Config(), n_agents=3)
    with pytest.raises(ValueError, match="perception_hz"):
        validate_config(make_config(perception_hz=7.0))
    with pytest.raises(ValueError, match="controller"):
        validate_config(make_config(controller="nope"))
    with pytest.raises(ValueError, match="nav_hz"):
        validate_config(make_config(nav_hz=-30.0))
    validate_config(Config(), n_agents=9)


def test_gains_file_round_trip(tmp_path):
    p = make_params(phi_n=4.5, tau=2.0)
    save_params(p, tmp_path / "g.json")
    q = load_params(tmp_path / "g.json")
    assert float(q.phi_n) == 4.5 and float(q.tau) == 2.0
    (tmp_path / "bad.json").write_text(json.dumps({"tau": -1}))
    with pytest.raises(ValueError, match="Params.tau"):
        load_params(tmp_path / "bad.json")


def test_config_settings_parse_set_text():
    values = config_settings(
        {"t_max": "12", "path_steps": "40", "collision_response": "contact",
         "baseline_eq5": "false", "grid_shape": "10,20,4", "camera.max_primitives": "none"}
    )  # fmt: skip
    assert values == {
        "t_max": 12.0, "planner.path_steps": 40, "collision_response": "contact",
        "baselines.baseline_eq5": False, "planner.grid_shape": (10, 20, 4),
        "camera.max_primitives": None,
    }  # fmt: skip
    with pytest.raises(ValueError, match="Config.planner.path_steps"):
        config_settings({"path_steps": "4.5"})
    assert np.isfinite(config_settings({"goal_radius": "3"})["goal_radius"])
