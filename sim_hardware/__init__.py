"""pdlor.sim_hardware: the PyBullet robot cell and the simulated devices over it.

Import what you need from the submodules (``pdlor.sim_hardware.world``,
``pdlor.sim_hardware.devices``); importing this package itself does not load PyBullet.
"""

__all__ = ["SimWorld", "SimWorldConfig", "SimArm", "SimForceTorque", "SimCamera"]


def __getattr__(name: str):  # noqa: ANN202 - lazy re-exports (PyBullet loads on first use)
    if name in ("SimWorld", "SimWorldConfig"):
        from pdlor.sim_hardware import world

        return getattr(world, name)
    if name in ("SimArm", "SimForceTorque", "SimCamera"):
        from pdlor.sim_hardware import devices

        return getattr(devices, name)
    raise AttributeError(f"module 'pdlor.sim_hardware' has no attribute {name!r}")
