"""The compiled control tick (setup.py, core/_native.py): what is compiled, the switch back to
Python source, and that both compute the same episode bit for bit."""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import pdlor
from pdlor import _native

REPO = Path(__file__).resolve().parents[2]
# An installed wheel, not this checkout (PDLOR_EDITABLE=1 or pip install -e: all Python).
INSTALLED = "site-packages" in pdlor.__file__

_EPISODE = r"""
import hashlib, json
import gymnasium as gym
import numpy as np
import pdlor.learning  # registers the env
from pdlor import _native
from pdlor.learning.envs.tool_assembly import ToolAssemblyConfig
from pdlor.learning.reference_policies import make_policy

env = gym.make("pdlor/ToolAssembly-v0", task="multi-tool", max_episode_steps=40,
               config=ToolAssemblyConfig(max_episode_steps=40))
policy = make_policy("spiral")
h = hashlib.sha256()
peak = 0.0
for seed in (3, 4):
    obs, _ = env.reset(seed=seed)
    policy.reset()
    h.update(obs["observation"].tobytes())
    while True:
        obs, r, term, trunc, info = env.step(policy(obs, env))
        h.update(obs["observation"].tobytes())
        h.update(np.float64(r).tobytes())
        w = np.asarray(info["wrench_ext_ft"], dtype=np.float64)
        h.update(w.tobytes())
        peak = max(peak, float(np.linalg.norm(w[:3])))
        if term or trunc:
            break
env.close()
print(json.dumps({"digest": h.hexdigest(), "peak_f_n": peak, "native": _native.status()}))
"""


def _run_episode(pure: bool) -> dict:
    env = dict(os.environ)
    env.pop(_native.ENV_PURE, None)
    if pure:
        env[_native.ENV_PURE] = "1"
    out = subprocess.run([sys.executable, "-c", _EPISODE], env=env, capture_output=True, text=True,
                         timeout=300, cwd=REPO / "tests")
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_every_listed_module_exists_and_ships_its_source():
    assert len(set(_native.MODULES)) == len(_native.MODULES)
    for name in _native.MODULES:
        spec = importlib.util.find_spec(name)
        assert spec is not None and spec.origin, name
        src = Path(spec.origin).parent / (name.rpartition(".")[2] + ".py")
        assert src.is_file(), f"{name}: no {src} beside {spec.origin} (PDLOR_PURE_PYTHON needs it)"


def test_status_says_what_each_module_runs_from_before_and_after_its_import():
    """status() names the file each listed module would load before it is imported (found,
    not imported) and the one it did load after; both agree with the module's __file__."""
    before = _native.status()
    for name in _native.MODULES:
        mod = importlib.import_module(name)
        suffix_ext = mod.__file__.endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES))
        assert _native.is_compiled(mod) == suffix_ext
        assert (name in before["compiled"]) == suffix_ext, (name, mod.__file__)
    after = _native.status()
    assert after == before and sorted(after["compiled"] + after["source"]) == sorted(_native.MODULES)
    assert _native.summary().startswith(f"{len(after['compiled'])} of {len(_native.MODULES)} ")


def test_pdlor_version_reports_without_loading_the_simulator():
    """``pdlor --version`` finds the modules without importing them: PyBullet stays unloaded
    (its import prints a banner) and the line says how many run compiled."""
    code = ("import sys; from pdlor import cli; cli.main(['--version']); "
            "print('pybullet' in sys.modules, 'pdlor.sim_hardware.world' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=REPO / "tests")
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.strip().splitlines()
    assert lines[-1] == "False False" and "pybullet build time" not in out.stdout
    assert lines[0].startswith(f"pdlor {pdlor.__version__}: ") and f"of {len(_native.MODULES)} control-tick" in lines[0]


@pytest.mark.skipif(not INSTALLED, reason="pdlor runs from this checkout (editable install): nothing is compiled")
@pytest.mark.skipif(importlib.util.find_spec("Cython") is None, reason="built without Cython: nothing is compiled")
def test_the_installed_wheel_runs_every_listed_module_compiled():
    """scripts/setup.sh builds the wheel with Cython: a module that failed to compile (setup.py
    lets it fall back to Python, with a warning in the build log) shows here."""
    if _native.pure_python_forced():
        pytest.skip("PDLOR_PURE_PYTHON is set in this environment")
    assert _native.status()["source"] == []


def test_pdlor_pure_python_loads_every_listed_module_from_source():
    env = dict(os.environ, **{_native.ENV_PURE: "1"})
    code = "import json; from pdlor import _native; print(json.dumps(_native.status()))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                         cwd=REPO / "tests")
    assert out.returncode == 0, out.stderr[-2000:]
    s = json.loads(out.stdout)
    assert s["compiled"] == [] and s["source"] == list(_native.MODULES) and s["pure_python_forced"] is True


@pytest.mark.slow
def test_compiled_and_python_source_run_an_episode_bit_for_bit_alike():
    """Two multi-tool episodes of the spiral policy (admittance, the hosted contact cell,
    safety, the simulated arm), once as installed and once with PDLOR_PURE_PYTHON=1: every
    observation, reward and contact wrench is the same bit for bit."""
    compiled, source = _run_episode(pure=False), _run_episode(pure=True)
    assert source["native"]["compiled"] == []
    if INSTALLED and importlib.util.find_spec("Cython") is not None and not _native.pure_python_forced():
        assert compiled["native"]["source"] == []  # the comparison is compiled against Python
    assert compiled["peak_f_n"] > 1.0  # the pegs touched the rack: contact code ran
    assert compiled["digest"] == source["digest"]
    assert compiled["peak_f_n"] == source["peak_f_n"]


def test_the_cython_shim_leaves_a_function_as_it_is():
    """Without Cython (a user's install of the wheel runs the compiled modules; a source run
    without Cython imports the shim) the type hints change nothing."""
    shim = _native.cython_shim

    def f(x, y):  # noqa: ANN001, ANN202
        return x / y

    g = shim.locals(x=shim.double, y=shim.double, i=shim.Py_ssize_t, n=shim.long)(f)
    assert g is f and g(1, 4) == 0.25
    assert shim.double is float and shim.Py_ssize_t is int and shim.long is int
