"""Packaging: the requirements admit the JAX releases they should, one version source, optional
extras with a message naming them, and no import-time side effect on XLA_FLAGS."""

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

import goflock_jax
from goflock_jax import cli, extras
from goflock_jax.params import make_config, validate_config

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PROJECT = PYPROJECT["project"]


def _requirements(items) -> dict[str, Requirement]:
    reqs = [Requirement(r) for r in items]
    return {r.name.lower().replace("_", "-"): r for r in reqs}


def test_jax_requirement_admits_newer_releases_and_leaves_jaxlib_to_jax():
    """The registry here serves JAX <= 0.10.2, so JAX 0.12 cannot be installed beside the
    project to try it: the requirement string is tested instead (pip applies the same rule)."""
    deps = _requirements(PROJECT["dependencies"])
    assert "jaxlib" not in deps
    jax_spec = deps["jax"].specifier
    for version in ("0.10.0", "0.10.2", "0.11.0", "0.12.0", "0.12.1"):
        assert jax_spec.contains(version), version
    assert not jax_spec.contains("0.9.2")  # older than anything tested


def test_extras_hold_the_optional_dependencies():
    deps = _requirements(PROJECT["dependencies"])
    for optional in ("mujoco", "mujoco-mjx", "evosax"):
        assert optional not in deps, optional
    opt = {k: _requirements(v) for k, v in PROJECT["optional-dependencies"].items()}
    assert str(opt["mjx"]["mujoco"].specifier) == str(opt["mjx"]["mujoco-mjx"].specifier)
    assert opt["mjx"]["mujoco"].specifier.contains("3.17.0")
    assert "evosax" in opt["tune"]
    dev = opt["dev"]["goflock-jax"]
    assert dev.extras >= {"mjx", "tune"}  # [dev] is everything the tests need
    for tool in ("pytest", "hypothesis", "ruff", "packaging"):
        assert tool in opt["dev"], tool


def test_one_version_source():
    assert "version" not in PROJECT.get("dynamic", [])
    assert goflock_jax.__version__ == PROJECT["version"]
    source = (Path(goflock_jax.__file__)).read_text()
    assert PROJECT["version"] not in source


def _fresh(code: str, **env_over) -> str:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | env_over
    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_import_leaves_xla_flags_alone_and_use_all_cores_sets_them():
    code = "import os, goflock_jax, jax; print(os.environ.get('XLA_FLAGS'), len(jax.devices()))"
    assert _fresh(code) == "None 1"
    code = (
        "import goflock_jax, jax; n = goflock_jax.use_all_cores(3); "
        "print(n, len(jax.devices()), goflock_jax.use_all_cores())"
    )
    assert _fresh(code) == "3 3 None"  # a second call leaves the setting alone
    code = (
        "import warnings, goflock_jax, jax; jax.numpy.zeros(1)\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always'); r = goflock_jax.use_all_cores()\n"
        "print(r, len(jax.devices()), 'already initialised' in str(w[0].message))"
    )
    assert _fresh(code) == "None 1 True"


def test_use_all_cores_refuses_a_bad_count():
    for bad in (0, -2, 1.5):
        with pytest.raises(ValueError, match="count"):
            goflock_jax.use_all_cores(bad)


def test_missing_extra_is_named(monkeypatch, tmp_path, capsys):
    with pytest.raises(extras.MissingExtra, match=r"goflock_jax\[mjx\]"):
        extras.require("goflock_no_such_module", "mjx")
    for name in ("mujoco", "mujoco.mjx"):
        monkeypatch.setitem(sys.modules, name, None)  # import now raises ImportError
    with pytest.raises(extras.MissingExtra, match=r"pip install 'goflock_jax\[mjx\]'"):
        validate_config(make_config(dynamics="quadrotor"))
    args = ["run", "--dynamics", "mjx", "--runs", "1", "--quiet", "--out", str(tmp_path)]
    assert cli.main(args) == 2
    assert "goflock_jax[mjx]" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "evosax", None)
    args = ["tune", "--method", "cmaes", "--quiet", "--out", str(tmp_path / "g.json")]
    assert cli.main(args) == 2
    assert "goflock_jax[tune]" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())  # refused before any flight


def _wheel_packages() -> list[str]:
    """The packages setuptools puts in the wheel, by the pyproject's own find rule."""
    from setuptools import find_packages

    rule = PYPROJECT["tool"]["setuptools"]["packages"]["find"]
    return find_packages(str(ROOT), include=rule["include"], exclude=rule.get("exclude", ()))


def test_wheel_holds_the_package_without_tests_or_sweeps():
    """tests/ and the study files in sweeps/ sit beside the package, not in it."""
    packages = _wheel_packages()
    assert "goflock_jax" in packages
    assert not [p for p in packages if p.split(".")[0] in ("tests", "sweeps")], packages
    assert (ROOT / "tests" / "conftest.py").exists() and not (
        ROOT / "goflock_jax" / "tests"
    ).exists()
    assert list((ROOT / "sweeps").glob("*.toml")) and not (ROOT / "goflock_jax" / "sweeps").exists()


@pytest.mark.slow
def test_built_package_has_no_tests_or_sweeps(tmp_path):
    """setuptools' build_py (what the wheel holds, without the wheel tool) on a copy of the
    project: the package and its data, no tests, no sweep files."""
    import shutil

    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copyfile(ROOT / name, src / name)
    for name in ("goflock_jax", "tests", "sweeps"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    lib = tmp_path / "lib"
    cmd = [sys.executable, "-c", "from setuptools import setup; setup()", "build_py",
           "--build-lib", str(lib)]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=src)
    assert out.returncode == 0, out.stderr
    names = [p.relative_to(lib).as_posix() for p in lib.rglob("*") if p.is_file()]
    assert "goflock_jax/cli.py" in names and "goflock_jax/native/wavefront.cc" in names
    assert "goflock_jax/studies/sweep.py" in names
    assert not [n for n in names if n.startswith(("tests/", "sweeps/", "goflock_jax/tests/"))]
    assert not [n for n in names if n.endswith(".toml")], names
