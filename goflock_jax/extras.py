"""Optional dependencies: a missing one is an error that names the extra to install."""

from __future__ import annotations

import importlib

# extra -> what needs it
EXTRAS = {
    "mjx": "the rigid-body drones (Config.dynamics = 'quadrotor' or 'mjx'; MuJoCo and MJX)",
    "tune": "the evolution strategies of goflock tune (--method cmaes/snes/openes; evosax)",
    "viz": "the replay views (videos: imageio, imageio-ffmpeg; recordings: rerun-sdk)",
}


class MissingExtra(ImportError):
    """An optional dependency is not installed; the message names the pip extra."""


def require(module: str, extra: str):
    """Import ``module``, or raise MissingExtra naming ``pip install 'goflock_jax[extra]'``."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise MissingExtra(
            f"{EXTRAS[extra]} needs the Python module {getattr(err, 'name', None) or module!r}, "
            f"which is not installed: pip install 'goflock_jax[{extra}]'"
        ) from err
