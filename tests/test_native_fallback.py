"""The native kernels' loader: the pure-JAX fallback (no compiler, GOFLOCK_NATIVE=0, a compiler
that hangs) with its warning, the flags per architecture, the cache key, a thread-safe first
load. Each case runs in a fresh process (the loader runs once per process)."""

import os
import shutil
import stat
import subprocess
import sys

import numpy as np
import pytest

from goflock_jax import native
from goflock_jax.params import make_config

# A 6 x 6 x 3 all-free grid: the far corner is 2 cube diagonals + 3 face diagonals from (0,0,0).
FAR_CORNER = 2 * np.sqrt(3) + 3 * np.sqrt(2)
PLAN = (
    "import jax.numpy as jnp; from goflock_jax import grid_astar, native; "
    "d = grid_astar.wavefront(jnp.ones((6, 6, 3), bool), jnp.array([0, 0, 0])); "
    "native.available(); print(native.available(), float(d[5, 5, 2]))"
)
COMPILER = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
needs_compiler = pytest.mark.skipif(COMPILER is None, reason="no C++ compiler")


def _plan(env) -> tuple[bool, float, str]:
    out = subprocess.run([sys.executable, "-c", PLAN], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    flag, value = out.stdout.split()
    return flag == "True", float(value), out.stderr


def _script(path, body: str) -> str:
    path.write_text("#!/bin/sh\n" + body + "\n")
    path.chmod(path.stat().st_mode | stat.S_IEXEC)
    return str(path)


def _env(tmp_path, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("CXX", "GOFLOCK_NATIVE")}
    env["GOFLOCK_NATIVE_CACHE"] = str(tmp_path / "cache")
    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    return env | extra


def test_no_compiler_on_path_falls_back_with_a_warning(tmp_path):
    """CXX unset and a PATH without c++/g++: pure JAX, the exact distance, one warning."""
    empty = tmp_path / "bin"
    empty.mkdir()
    used, value, err = _plan(_env(tmp_path, PATH=str(empty)))
    assert not used
    assert abs(value - FAR_CORNER) < 1e-5
    assert err.count("no C++ compiler found") == 1
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").glob("*.so"))


def test_native_off_warns_once(tmp_path):
    used, value, err = _plan(_env(tmp_path, GOFLOCK_NATIVE="0"))
    assert not used
    assert abs(value - FAR_CORNER) < 1e-5
    assert err.count("GOFLOCK_NATIVE=0") == 1


def test_a_compiler_that_hangs_times_out_and_falls_back(tmp_path):
    hang = _script(tmp_path / "slow-c++", "sleep 60")
    used, value, err = _plan(_env(tmp_path, CXX=hang, GOFLOCK_NATIVE_TIMEOUT="1"))
    assert not used
    assert abs(value - FAR_CORNER) < 1e-5
    assert "did not finish within 1 s" in err and "pure JAX" in err


def test_target_clones_only_on_x86_64_linux():
    assert "-DGOFLOCK_TARGET_CLONES" in native.build_flags("x86_64", "linux")
    for machine, system in (("aarch64", "linux"), ("arm64", "darwin"), ("x86_64", "darwin")):
        flags = native.build_flags(machine, system)
        assert flags == native.FLAGS, (machine, system)


@needs_compiler
def test_source_builds_without_target_clones(tmp_path):
    """The flags of a non-x86 machine (no target_clones) compile here too."""
    import jax

    flags = native.build_flags("aarch64", "linux")
    cmd = [COMPILER, *flags, "-isystem", jax.ffi.include_dir(), str(native.SOURCE)]
    done = subprocess.run([*cmd, "-o", str(tmp_path / "lib.so")], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


@needs_compiler
def test_cache_key_includes_the_compiler_version(tmp_path, monkeypatch):
    """Two compilers that differ only in their --version line get two libraries. (A one-line
    source stands in for the kernels: the key, not the build, is under test.)"""
    monkeypatch.setenv("GOFLOCK_NATIVE_CACHE", str(tmp_path / "cache"))
    tiny = tmp_path / "tiny.cc"
    tiny.write_text('extern "C" int goflock_tiny() { return 1; }\n')
    monkeypatch.setattr(native, "SOURCE", tiny)
    libs = set()
    for version in ("c++ (fake) 1.0", "c++ (fake) 2.0"):
        wrapper = tmp_path / f"cxx-{version[-3:]}"
        body = f'if [ "$1" = --version ]; then echo "{version}"; exit 0; fi\nexec {COMPILER} "$@"'
        libs.add(native._build(_script(wrapper, body)))
    assert len(libs) == 2 and all(p.exists() for p in libs)
    again = native._build(str(tmp_path / "cxx-1.0"))
    assert again in libs  # the same compiler finds its library in the cache


@needs_compiler
def test_first_load_is_thread_safe(tmp_path):
    """Eight threads asking for the kernels at once in a fresh process: one build, all True."""
    code = (
        "import threading, time; from goflock_jax import native\n"
        "calls = []; build = native._build\n"
        "def counted(c):\n"
        "    calls.append(c); time.sleep(0.5); return build(c)\n"
        "native._build = counted\n"
        "out = []\n"
        "ts = [threading.Thread(target=lambda: out.append(native._load())) for _ in range(8)]\n"
        "[t.start() for t in ts]; [t.join() for t in ts]\n"
        "print(len(calls), all(out), len(out))\n"
    )
    env = _env(tmp_path)
    # the kernels' usual cache (built once by this suite): the test is the lock, not the build
    env.pop("GOFLOCK_NATIVE_CACHE")
    if "GOFLOCK_NATIVE_CACHE" in os.environ:
        env["GOFLOCK_NATIVE_CACHE"] = os.environ["GOFLOCK_NATIVE_CACHE"]
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", "True", "8"]


@needs_compiler
@pytest.mark.slow  # two fresh processes compile a depth study each (~1-2 min on 2 cores)
def test_depth_study_is_the_same_without_the_kernels(tmp_path):
    """`goflock run --perception depth` with the kernels and with GOFLOCK_NATIVE=0: the same
    runs.csv, byte for byte."""
    from goflock_jax import world as world_lib

    path = tmp_path / "wall.json"
    world_lib.save_world(
        world_lib.make_world(
            boxes=[{"center": [8.0, 0.3, 0.0], "size": [1.0, 5.0, 100.0], "yaw": 0.2}],
            bounds=[[0.0, -8.0, 0.0], [20.0, 8.0, 6.0]],
            starts=[[2.0, -1.5, 3.0], [2.0, 1.5, 3.0], [3.5, 0.0, 3.0]], goal=[17.0, 0.0, 3.0],
        ),
        path,
    )  # fmt: skip
    csvs, errs = [], []
    for native_on in ("1", "0"):
        out = tmp_path / f"native-{native_on}"
        cmd = [sys.executable, "-m", "goflock_jax.cli", "run", "--world", str(path),
               "--perception", "depth", "--runs", "2", "--chunk", "2", "--quiet",
               "--set", "t_max=4", "--set", "n_neighbours=2", "--set", "pos_noise_std=0.1",
               "--out", str(out)]  # fmt: skip
        env = _env(tmp_path, GOFLOCK_NATIVE=native_on)
        done = subprocess.run(cmd, env=env, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr[-2000:]
        csvs.append((out / "runs.csv").read_text())
        errs.append(done.stderr)
    assert "pure JAX" not in errs[0] and "GOFLOCK_NATIVE=0" in errs[1]
    assert csvs[0] == csvs[1]
    assert csvs[0].count("\n") == 3  # the header and both runs


def test_kernels_resolve_as_configured(monkeypatch):
    """Config.kernels: xla is always xla, auto is native exactly where the kernels load on the
    CPU backend, native elsewhere is a clear error, an unknown name is rejected."""

    import jax

    from goflock_jax.params import validate_config

    assert native.resolve("xla") == "xla"
    assert native.resolve("auto") == ("native" if native.available() else "xla")
    if native.available():
        assert native.resolve("native") == "native"
    with pytest.raises(ValueError, match="kernels 'fast'"):
        native.resolve("fast")
    with pytest.raises(ValueError, match="Config.kernels"):
        validate_config(make_config(kernels="fast"))
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert not native.available()
    assert native.resolve("auto") == "xla"
    with pytest.raises(ValueError, match="backend 'gpu'"):
        native.resolve("native")


RESOLVE = (
    "from goflock_jax import native; print(native.resolve('auto'))\n"
    "try:\n    native.resolve('native')\nexcept ValueError as e:\n    print(e)\n"
)


def test_native_off_resolves_auto_to_xla_and_refuses_native(tmp_path):
    out = subprocess.run([sys.executable, "-c", RESOLVE], capture_output=True, text=True,
                         env=_env(tmp_path, GOFLOCK_NATIVE="0"))  # fmt: skip
    assert out.returncode == 0, out.stderr
    auto, error = out.stdout.strip().splitlines()
    assert auto == "xla"
    assert "kernels = 'native'" in error and "GOFLOCK_NATIVE=0" in error


def test_study_records_the_kernels_that_ran(tmp_path, world_file):
    """study.json's config names the resolved kernels, never "auto"."""
    import json

    from goflock_jax import cli

    out = tmp_path / "study"
    args = ["run", "--world", str(world_file), "--runs", "1", "--out", str(out), "--quiet",
            "--set", "t_max=0.5", "--set", "grid_cell=1.0", "--set", "n_neighbours=2"]  # fmt: skip
    assert cli.main(args) == 0  # kernels = "auto"
    recorded = json.loads((out / "study.json").read_text())["config"]["kernels"]
    assert recorded == ("native" if native.available() else "xla")
