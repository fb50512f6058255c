"""Map the repository's top-level folders into one namespace, ``pdlor.*``.

``core/`` is the root package ``pdlor`` (not a folder named ``pdlor/``: a wheel install would be
shadowed by it whenever the repository root is on ``sys.path``). Every other folder becomes
``pdlor.<folder>``; subpackages are computed, so a wheel can never silently lack one.
"""

from setuptools import find_packages, setup

SUBPACKAGES = ("drivers", "kinematics", "control", "learning", "sim_hardware")

packages = ["pdlor"] + [f"pdlor.{p}" for p in find_packages(where="core")]
package_dir = {"pdlor": "core"}
for root in SUBPACKAGES:
    packages.append(f"pdlor.{root}")
    package_dir[f"pdlor.{root}"] = root
    packages += [f"pdlor.{root}.{p}" for p in find_packages(where=root)]

setup(packages=packages, package_dir=package_dir)
