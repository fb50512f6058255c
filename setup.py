"""Map the repository's top-level folders into one namespace, ``pdlor.*``, and compile the
control tick's modules with Cython.

``core/`` is the root package ``pdlor`` (not a folder named ``pdlor/``: a wheel install would be
shadowed by it whenever the repository root is on ``sys.path``). Every other folder becomes
``pdlor.<folder>``; subpackages are computed, so a wheel can never silently lack one.

Compiled modules: those listed in ``core/_native.py`` (``MODULES``), plain Python compiled as it
is. Only a wheel build compiles them; the ``.py`` files ship too, and each module falls back to
Python when it does not compile (a warning in the build log). Nothing is compiled:
* without Cython at build time (``pip install .`` brings the pinned one through
  ``[build-system]``; ``--no-build-isolation`` uses the environment's),
* with ``PDLOR_PURE_PYTHON=1`` at build time,
* in an editable install (``pip install -e .``): an extension module beside its source would
  shadow every later edit of the ``.py``.
"""

import ast
import os
import sys
from pathlib import Path

from setuptools import Extension, find_packages, setup
from setuptools.command.build_ext import build_ext

SUBPACKAGES = ("drivers", "kinematics", "control", "learning", "sim_hardware")
HERE = Path(__file__).resolve().parent

packages = ["pdlor"] + [f"pdlor.{p}" for p in find_packages(where="core")]
package_dir = {"pdlor": "core"}
for root in SUBPACKAGES:
    packages.append(f"pdlor.{root}")
    package_dir[f"pdlor.{root}"] = root
    packages += [f"pdlor.{root}.{p}" for p in find_packages(where=root)]


def native_modules() -> tuple[str, ...]:
    """``MODULES`` of core/_native.py, read as a literal (pdlor is not importable here)."""
    tree = ast.parse((HERE / "core" / "_native.py").read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "MODULES" for t in node.targets):
            return tuple(ast.literal_eval(node.value))
    raise RuntimeError("core/_native.py defines no MODULES")


def module_source(name: str) -> str:
    """``pdlor.x`` -> core/x.py, ``pdlor.<folder>.x`` -> <folder>/x.py (relative path)."""
    parts = name.split(".")[1:]
    folder = "core" if parts[0] not in SUBPACKAGES else parts.pop(0)
    return "/".join([folder, *parts]) + ".py"


# -ffp-contract=off: no fused multiply-add, so compiled arithmetic rounds as Python's does on
# every architecture (gcc contracts by default where the CPU has FMA, aarch64 among them).
_CFLAGS = [] if sys.platform == "win32" else ["-O2", "-g0", "-ffp-contract=off"]
extensions = [Extension(n, [module_source(n)], optional=True, extra_compile_args=_CFLAGS)
              for n in native_modules()]


class BuildNative(build_ext):
    """Cythonizes the listed modules when that is wanted and possible, else builds nothing."""

    def _skip_reason(self) -> str | None:
        if self.inplace or getattr(self, "editable_mode", False):
            return "an editable or in-place build"
        if os.environ.get("PDLOR_PURE_PYTHON", "").strip().lower() in ("1", "true", "yes", "on"):
            return "PDLOR_PURE_PYTHON is set"
        try:
            import Cython.Build  # noqa: F401
        except ImportError:
            return "Cython is not installed"
        return None

    def finalize_options(self) -> None:
        # Before the base class takes the extensions: it prepares each one it is given.
        if self.distribution.ext_modules and self._skip_reason() is None:
            from Cython.Build import cythonize

            jobs = os.cpu_count() or 1
            self.distribution.ext_modules = cythonize(
                self.distribution.ext_modules, build_dir=os.path.join("build", "cython"), quiet=True,
                nthreads=jobs if jobs > 1 else 0,
                compiler_directives={"language_level": 3, "binding": True, "annotation_typing": False},
            )
        super().finalize_options()
        if not self.parallel:
            self.parallel = os.cpu_count() or 1

    def run(self) -> None:
        why = self._skip_reason()
        if why is not None:
            print(f"pdlor: not compiling the control tick's modules ({why}); they run as Python")
            self.extensions = []
            return
        super().run()


setup(packages=packages, package_dir=package_dir, ext_modules=extensions,
      cmdclass={"build_ext": BuildNative})
