"""Fixtures of the unit tests."""

from __future__ import annotations

import numpy as np
import pytest

from pdlor.drivers.base import ArmState, Wrench
from pdlor.geometry import Pose

DT = 0.002
Q0 = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])


class TrackingLoop:
    """Drives a ControlPipeline tick by tick (2 ms); the arm follows the command exactly (the
    measured state is the previous command), the wrench is zero unless a tick is given one."""

    def __init__(self, pipe, q0: np.ndarray = Q0) -> None:  # noqa: ANN001
        self.pipe = pipe
        self.q = np.asarray(q0, dtype=np.float64).copy()
        self.dq = np.zeros(6)
        self.t = 0.0
        self.outs = []

    def tick(self, wrench_ft=None):  # noqa: ANN001, ANN201
        st = ArmState(self.t, self.q.copy(), self.dq.copy(), Pose.identity())
        w = Wrench(self.t, np.zeros(3), np.zeros(3)) if wrench_ft is None else Wrench.from_array(self.t, wrench_ft)
        out = self.pipe.tick(st, w, self.t)
        if out.q_cmd_rad is not None:
            self.q, self.dq = out.q_cmd_rad, out.dq_cmd_rad_s
        self.outs.append(out)
        self.t += DT
        return out

    def run(self, n: int) -> list:
        return [self.tick() for _ in range(n)]


@pytest.fixture
def track():
    """:class:`TrackingLoop`, to build around a pipeline: ``loop = track(pipe)``."""
    return TrackingLoop


@pytest.fixture(scope="module")
def world():
    """A PyBullet :class:`~pdlor.sim_hardware.world.SimWorld` at the defaults, one per test
    module (building one costs about a second)."""
    from pdlor.sim_hardware.world import SimWorld, SimWorldConfig

    w = SimWorld(SimWorldConfig())
    yield w
    w.close()


@pytest.fixture
def w(world):  # noqa: ANN001, ANN201
    """The module's world, reset to home with an active arm and no contact model (each test
    starts clean)."""
    from pdlor.drivers.base import Lifecycle

    world.set_contact_model(None)
    world.reset()
    devs = world.devices()
    if devs.arm.lifecycle is not Lifecycle.ACTIVE:
        devs.arm.activate()
    world.step(5)
    return world
