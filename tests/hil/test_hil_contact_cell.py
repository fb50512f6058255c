"""Hardware-in-the-loop against insertion-grade contact: ``pdlor daemon --hardware hil
--hil-spawn --config configs/hil_contact_cell.toml``, whose simulator hosts the millimetre
contact cell (``[sim] contact_cell = true`` in the config the daemon hands to ``pdlor sim
robot``). The real drivers do the work: ur_rtde
moves the arm through the simulated controller, the ATI CAN driver reads the cell's contact
force as gauge counts over CAN frames.

Measured on the development machine (0.005 m/s moves): pegs aligned with the holes go 6 mm in
with no contact force (|F| < 0.1 N); with the tool turned 60 degrees the pegs land on the face
between the holes and a command 0.2 mm into it reads Fz = 29.9 N at the flange (base axes; the cell's
drive spring, 2e5 N/m, against the arm's stiffness)."""

from __future__ import annotations

import math
import os
import random
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.hil, pytest.mark.slow]

CONFIG = (Path(__file__).resolve().parents[2] / "configs" / "hil_contact_cell.toml").read_text()
"""The shipped config: ``[sim] contact_cell = true`` (and a staleness limit for a shared machine)."""
TOOL = 1  # the middle tool flange


def _loopback_host() -> str:
    """A 127.x.y.z address for the simulated UR (its ports are fixed; only the host varies)."""
    r = random.Random(os.getpid() ^ time.monotonic_ns())
    return f"127.{r.randint(1, 254)}.{r.randint(1, 254)}.{r.randint(2, 254)}"


@pytest.fixture(scope="module")
def hil(daemon_starter) -> Iterator:  # noqa: ANN001
    host = _loopback_host()
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:  # a free port for the simulator
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    d = daemon_starter("--hardware", "hil", "--hil-spawn", "--no-camera", "--ur-host", host,
                       "--hil-endpoint", f"tcp/127.0.0.1:{port}", robot_id="hilcontact", config_text=CONFIG)
    yield d
    assert d.stop() == 0, d.log()[-3000:]


@pytest.fixture(scope="module")
def geometry():
    """The mated flange pose of the middle tool (T_base_flange, z into the holes) and the
    flange -> tool0 transform, from the simulator's own default world and kinematics."""
    from pdlor.kinematics import UR10Kinematics
    from pdlor.sim_hardware.world import SimWorld, SimWorldConfig

    with SimWorld(SimWorldConfig()) as w:
        T_mate = w.object_poses_b()[f"tool_flange{TOOL}"].copy()
        peg_length = w.config.tool_geometry.peg_length_m
    kin = UR10Kinematics()
    q = np.array([0.0, -1.0, 1.0, 0.0, 0.5, 0.0])
    T_flange_tool0 = np.linalg.inv(kin.fk(q, "flange")) @ kin.fk(q, "tool0")
    return T_mate, peg_length, T_flange_tool0, kin


def _tool0_for(geometry, height_m: float, yaw_rad: float = 0.0) -> np.ndarray:
    """T_base_tool0 with the peg tips ``height_m`` above the tool face (negative: below it),
    the tool turned ``yaw_rad`` about the hole axis."""
    T_mate, peg_length, T_flange_tool0, _ = geometry
    T = T_mate.copy()
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    T[:3, :3] = T[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] -= T[:3, 2] * (peg_length + height_m)
    return T @ T_flange_tool0


def _settled(c):  # noqa: ANN001, ANN202
    """State and wrench after the arm came to rest (0.3 s of 500 Hz samples)."""
    time.sleep(0.3)
    return c.state(), c.wrench()


def test_aligned_pegs_enter_the_holes_through_the_real_drivers(hil, geometry) -> None:  # noqa: ANN001
    T_mate, _, _, kin = geometry
    with hil.client(timeout_s=10.0) as c:
        c.wait_state()
        c.move_pose(_tool0_for(geometry, 0.002), 0.1, 0.5, wait=True, timeout_s=30.0)
        c.move_pose(_tool0_for(geometry, -0.006), 0.005, 0.1, wait=True, timeout_s=30.0)
        st, wr = _settled(c)
        depths = [float((kin.fk(np.asarray(st.q_rad), f"peg{j}")[:3, 3] - T_mate[:3, 3]) @ T_mate[:3, 2])
                  for j in range(3)]
        print(f"6 mm in: peg depths {np.round(np.array(depths) * 1e3, 2)} mm, "
              f"|F| {np.linalg.norm(wr.wrench_ctrl[:3]):.2f} N")
        assert np.allclose(depths, 0.006, atol=5e-4), depths
        assert np.linalg.norm(wr.wrench_ctrl[:3]) < 2.0, wr.wrench_ctrl  # 6 mm in, nothing in the way
        assert st.safety_mode == 1 and not st.protective_stop
        c.move_pose(_tool0_for(geometry, 0.003), 0.02, 0.2, wait=True, timeout_s=30.0)


def test_pegs_between_the_holes_press_on_the_face_and_the_can_sensor_reads_it(hil, geometry) -> None:  # noqa: ANN001
    """Turned 60 degrees, each peg is 30 mm from the nearest hole: on the cell's tool face."""
    with hil.client(timeout_s=10.0) as c:
        c.wait_state()
        c.move_pose(_tool0_for(geometry, 0.003), 0.1, 0.5, wait=True, timeout_s=30.0)
        c.move_pose(_tool0_for(geometry, 0.001, math.pi / 3), 0.05, 0.5, wait=True, timeout_s=30.0)
        _, free = _settled(c)
        assert np.linalg.norm(free.wrench_ctrl[:3]) < 2.0, free.wrench_ctrl  # 1 mm above: no contact yet
        c.move_pose(_tool0_for(geometry, -0.0002, math.pi / 3), 0.002, 0.05)  # 0.2 mm into the face
        time.sleep(2.0)
        st, wr = _settled(c)
        f = np.asarray(wr.wrench_ctrl[:3])
        print(f"0.2 mm into the face between the holes: F {np.round(f, 2)} N (base axes)")
        assert 10.0 < f[2] < 60.0, f  # the face pushes the tool up (base axes)
        assert np.linalg.norm(f[:2]) < 0.2 * f[2], f
        assert st.safety_mode == 1 and not st.protective_stop  # under the 100 N limit
        c.move_pose(_tool0_for(geometry, 0.003, math.pi / 3), 0.02, 0.2, wait=True, timeout_s=30.0)
        _, after = _settled(c)
        assert np.linalg.norm(after.wrench_ctrl[:3]) < 2.0, after.wrench_ctrl
