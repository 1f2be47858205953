"""Settings from the command line and files: ``--set FIELD=VALUE`` strings, ``--config`` TOML
files and sweep-file settings, sorted into Params, Physics and Config overrides."""

from __future__ import annotations

import tomllib
from pathlib import Path

from goflock_jax.params import config_settings
from goflock_jax.physics import PHYSICS_DEFAULTS
from goflock_jax.types import PARAM_DEFAULTS


def split_settings(items: dict) -> tuple[dict, dict, dict]:
    """Sort FIELD → value pairs into Params, Physics and Config overrides; the Config ones by
    canonical name (``planner.grid_shape``, parsed: `params.config_settings`), so dotted and
    bare names, and TOML tables of a group (``[config.planner]``), all work. Unknown names are
    errors."""
    params, physics, config = {}, {}, {}
    for name, value in items.items():
        if name in PARAM_DEFAULTS:
            params[name] = value
        elif name in PHYSICS_DEFAULTS:
            physics[name] = value
        else:
            config[name] = value
    return params, physics, config_settings(config)


def read_toml(path: str) -> dict:
    """A --config TOML file as flat FIELD → value pairs ([params] / [physics] / [config] tables
    merged in; a group's table stays a table)."""
    data = tomllib.loads(Path(path).read_text())
    flat = {}
    for key, value in data.items():
        if isinstance(value, dict) and key in ("params", "physics", "config"):
            flat.update(value)
        else:
            flat[key] = value
    return flat


def parse_set(items: list[str]) -> dict:
    """``--set FIELD=VALUE`` strings as FIELD → VALUE text."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE")
        name, value = item.split("=", 1)
        out[name.strip()] = value.strip()
    return out
