"""Which modules a wheel build compiles with Cython, and a switch back to their Python source.

The control tick (devices, pipeline, safety, the simulated world and arm) runs 500 times a
second of simulated time, and in lockstep as fast as it can: its cost is the interpreter's,
spread over many small functions. ``setup.py`` compiles the modules listed in ``MODULES``
(plain Python; a few float kernels type their locals with ``@cython.locals``, which does
nothing as Python, see ``_CythonShim``) into extension modules when Cython is installed at
build time; the ``.py`` files ship beside them, and a failed compile leaves a module in
Python. The results are the same bit for bit (``tests/unit/test_native.py``). Compiled code
is faster on warm caches (lockstep) and slower after an idle wait (the realtime loop's): the
README's Development section has both figures.

``PDLOR_PURE_PYTHON=1`` in the environment, before ``pdlor`` is first imported, loads every
listed module from its source instead: for debuggers, profilers (line_profiler, cProfile see
inside compiled functions only as one call) and for comparing the two.

This file imports nothing from pdlor and is read by ``setup.py`` as text (``MODULES`` must stay
a literal tuple of strings).
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys

MODULES = (
    "pdlor.clock",
    "pdlor.geometry",
    "pdlor.hardware",
    "pdlor.robot_loop",
    "pdlor.drivers.base",
    "pdlor.kinematics.model",
    "pdlor.control._fast",
    "pdlor.control.admittance",
    "pdlor.control.pd_force",
    "pdlor.control.pipeline",
    "pdlor.control.safety",
    "pdlor.control.smoothing",
    "pdlor.control.wrench",
    "pdlor.sim_hardware.contact_cell",
    "pdlor.sim_hardware.devices",
    "pdlor.sim_hardware.world",
)
"""Dotted names of the modules that a wheel build compiles (the control tick's path)."""

ENV_PURE = "PDLOR_PURE_PYTHON"


class _CythonShim:
    """Stands in for the ``cython`` module where Cython is not installed (it is needed only to
    build the wheel). A listed module may type the locals of a float-heavy function, written in
    plain Python, for the compiler::

        try:
            import cython
        except ImportError:
            from pdlor._native import cython_shim as cython

        @cython.locals(i=cython.Py_ssize_t, x=cython.double)
        def f(...): ...

    Compiled, ``x`` is a C double (IEEE binary64, as a Python float; the build turns off
    fused multiply-add); run as Python, the decorator does nothing. Only the names used in
    pdlor are here."""

    double = float
    Py_ssize_t = int
    long = int

    @staticmethod
    def locals(**_types: object):  # noqa: ANN205
        return lambda f: f


cython_shim = _CythonShim()


def pure_python_forced() -> bool:
    """Whether ``PDLOR_PURE_PYTHON`` asks for the Python source of every listed module."""
    return os.environ.get(ENV_PURE, "").strip().lower() in ("1", "true", "yes", "on")


class _SourceFirst(importlib.abc.MetaPathFinder):
    """Finds a listed module's ``.py`` in its package's path, ahead of the compiled one."""

    def find_spec(self, fullname: str, path, target=None):  # noqa: ANN001
        if fullname not in MODULES:
            return None
        leaf = fullname.rpartition(".")[2] + ".py"
        for entry in path if path is not None else sys.path:
            src = os.path.join(entry, leaf)
            if os.path.isfile(src):
                return importlib.util.spec_from_file_location(fullname, src)
        return None


def install_source_finder() -> None:
    """Load the listed modules from source from now on (idempotent; an already imported
    module stays as it was)."""
    if not any(isinstance(f, _SourceFirst) for f in sys.meta_path):
        sys.meta_path.insert(0, _SourceFirst())


def is_compiled(module: object) -> bool:
    """Whether an imported module is an extension module (its file ends in an extension
    suffix such as ``.cpython-311-x86_64-linux-gnu.so``)."""
    return _is_extension(getattr(module, "__file__", None) or "")


def _is_extension(path: str) -> bool:
    return path.endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES))


def _origin(name: str) -> str:
    """The file a listed module runs from: the imported module's, else the one an import
    would load now (found, not imported: PyBullet, say, is not loaded for this)."""
    mod = sys.modules.get(name)
    if mod is not None:
        return getattr(mod, "__file__", None) or ""
    spec = importlib.util.find_spec(name)
    return (spec.origin or "") if spec is not None else ""


def status() -> dict[str, object]:
    """Which listed modules run compiled (imported) or would (not yet imported): ``compiled``
    and ``source`` (dotted names), and ``pure_python_forced``."""
    compiled, source = [], []
    for name in MODULES:
        (compiled if _is_extension(_origin(name)) else source).append(name)
    return {"compiled": compiled, "source": source, "pure_python_forced": pure_python_forced()}


def summary(verbose: bool = False) -> str:
    """``N of M control-tick modules compiled``, and with ``verbose`` one line per module."""
    s = status()
    forced = " (PDLOR_PURE_PYTHON is set)" if s["pure_python_forced"] else ""
    lines = [f"{len(s['compiled'])} of {len(MODULES)} control-tick modules compiled{forced}"]
    if verbose:
        lines += [f"  {'compiled' if n in s['compiled'] else 'source  '}  {n}" for n in MODULES]
    return "\n".join(lines)

