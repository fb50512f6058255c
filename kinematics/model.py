"""Pinocchio model of the UR10 with pdlor's tool frames.

Frames (all poses returned are in the UR controller ``base`` frame, ``T_base_<frame>``):

* ``base``: the controller base (URDF ``base``; URDF ``base_link`` is it rotated 180 deg about z)
* ``tool0``: UR's flange frame (DH flange)
* ``ft_sensor``: the F/T sensor's measurement frame, ``ToolGeometry.ft_offset_m`` along tool0 z
* ``flange``: the face of the end flange that carries the pegs
* ``peg0`` .. ``peg{n-1}``: each peg's tip, z along the insertion direction (tool0 z)
* ``camera_color_optical``: the camera, fixed to the base (on its gimbal), ``T_base_camera``

Model (description) and data (workspace) are kept apart as in Pinocchio's examples; one
:class:`UR10Kinematics` is not thread-safe (it owns its ``data``).
"""

from __future__ import annotations

import re
import tempfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from pdlor.errors import ConfigError

JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)

# UR's published UR10 DH parameters (standard DH), metres and radians.
UR10_DH_D = (0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922)
UR10_DH_A = (0.0, -0.612, -0.5723, 0.0, 0.0, 0.0)
UR10_DH_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)


def dh_forward(q_rad: np.ndarray) -> np.ndarray:
    """Reference FK from UR's DH table: ``T_base_tool0`` as a 4x4 matrix."""
    T = np.eye(4)
    for i in range(6):
        ct, st = np.cos(q_rad[i]), np.sin(q_rad[i])
        ca, sa = np.cos(UR10_DH_ALPHA[i]), np.sin(UR10_DH_ALPHA[i])
        A = np.array(
            [
                [ct, -st * ca, st * sa, UR10_DH_A[i] * ct],
                [st, ct * ca, -ct * sa, UR10_DH_A[i] * st],
                [0.0, sa, ca, UR10_DH_D[i]],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        T = T @ A
    return T


def _xyz_rpy_matrix(xyz: tuple[float, float, float], rpy: tuple[float, float, float] = (0, 0, 0)) -> np.ndarray:
    r, p, y = rpy
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ Rx
    T[:3, 3] = xyz
    return T


_F64 = np.dtype(np.float64)


@dataclass(frozen=True)
class ToolGeometry:
    """What is mounted on tool0, along tool0's z axis (metres)."""

    ft_offset_m: float = 0.0175
    """tool0 to the F/T sensor's measurement frame (ATI Mini45-like, measurement at mid-height)."""
    flange_offset_m: float = 0.045
    """tool0 to the peg-carrying face of the end flange."""
    peg_length_m: float = 0.0144
    """Peg length, paper Table 2 (14.40 mm); peg frames sit at the tips."""
    peg_positions_m: tuple[tuple[float, float], ...] = (
        (0.030, 0.0),
        (-0.015, 0.025980762113533),
        (-0.015, -0.025980762113533),
    )
    """Peg axes on the flange face, (x, y) in the flange frame; default three at 30 mm radius."""
    camera_pose_b: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (0.45, -0.55, 0.75),
        (-2.35619449, 0.0, 0.0),
    )
    """Camera pose in the base frame: (xyz metres, roll-pitch-yaw radians)."""


def urdf_path() -> Path:
    """The UR10 URDF shipped by the ``example-robot-data`` package."""
    import sysconfig

    for key in ("purelib", "platlib"):
        p = Path(sysconfig.get_paths()[key]) / "cmeel.prefix/share/example-robot-data/robots"
        f = p / "ur_description/urdf/ur10_robot.urdf"
        if f.exists():
            return f
    raise ConfigError("ur10_robot.urdf not found: install the example-robot-data package")


@lru_cache(maxsize=1)
def resolved_urdf_path() -> Path:
    """A copy of the URDF with ``package://`` mesh paths made absolute (PyBullet needs it)."""
    src = urdf_path()
    robots = src.parents[2]
    text = src.read_text()
    text = re.sub(r"package://example-robot-data/robots/", str(robots) + "/", text)
    out = Path(tempfile.gettempdir()) / f"pdlor_ur10_{abs(hash(str(src)))}.urdf"
    if not out.exists() or out.read_text() != text:
        out.write_text(text)
    return out


@dataclass
class IkResult:
    q_rad: np.ndarray
    success: bool
    iterations: int
    position_error_m: float
    rotation_error_rad: float
    message: str = ""


@dataclass
class UR10Kinematics:
    """FK, frame Jacobians and damped-least-squares IK for the UR10 plus the tool frames."""

    tool: ToolGeometry = field(default_factory=ToolGeometry)

    def __post_init__(self) -> None:
        import eigenpy
        import pinocchio as pin

        self._pin = pin
        self._llt = eigenpy.LLT
        model = pin.buildModelFromUrdf(str(urdf_path()))
        tool0 = model.getFrameId("tool0")
        parent_joint = model.frames[tool0].parentJoint
        M_j_tool0 = model.frames[tool0].placement

        def add(name: str, T_tool0_frame: np.ndarray) -> None:
            placement = M_j_tool0 * pin.SE3(T_tool0_frame[:3, :3], T_tool0_frame[:3, 3])
            model.addFrame(pin.Frame(name, parent_joint, tool0, placement, pin.FrameType.OP_FRAME))

        add("ft_sensor", _xyz_rpy_matrix((0, 0, self.tool.ft_offset_m)))
        add("flange", _xyz_rpy_matrix((0, 0, self.tool.flange_offset_m)))
        for i, (x, y) in enumerate(self.tool.peg_positions_m):
            add(f"peg{i}", _xyz_rpy_matrix((x, y, self.tool.flange_offset_m + self.tool.peg_length_m)))
        self.model = model
        self.data = model.createData()
        # fk's own workspace: its joint placements stay those of the last q it was given, so
        # several frames at one q (the control tick asks for tool0, ft_sensor and flange) pay
        # for the joint placements once. Nothing else writes it (jacobian, ik, and anyone using
        # ``data`` leave it alone).
        self._fk_data = model.createData()
        self._fk_q: bytes | None = None
        self._damp_eye: dict[float, np.ndarray] = {}
        self._base_id = model.getFrameId("base")
        self._ids = {f.name: i for i, f in enumerate(model.frames)}
        self.q_min_rad = np.array(model.lowerPositionLimit)
        self.q_max_rad = np.array(model.upperPositionLimit)
        self.dq_max_rad_s = np.array(model.velocityLimit)
        pin.framesForwardKinematics(model, self.data, np.zeros(6))
        self._oMbase_inv = self.data.oMf[self._base_id].inverse()
        self._oMbase = self.data.oMf[self._base_id].copy()
        if model.nq != 6 or model.nv != 6:
            raise ConfigError(f"expected a 6-joint revolute arm, got nq={model.nq} nv={model.nv}")
        xyz, rpy = self.tool.camera_pose_b
        self.T_base_camera = _xyz_rpy_matrix(xyz, rpy)

    @property
    def frame_names(self) -> list[str]:
        return ["base", "tool0", "ft_sensor", "flange"] + [f"peg{i}" for i in range(self.n_pegs)] + [
            "camera_color_optical"
        ]

    @property
    def n_pegs(self) -> int:
        return len(self.tool.peg_positions_m)

    def frame_id(self, frame: str) -> int:
        try:
            return self._ids[frame]
        except KeyError:
            raise ConfigError(f"unknown frame {frame!r}; known: {self.frame_names}") from None

    def fk(self, q_rad: np.ndarray, frame: str = "tool0") -> np.ndarray:
        """``T_base_<frame>`` (4x4) at joint positions ``q_rad``."""
        if frame == "camera_color_optical":
            return self.T_base_camera.copy()
        pin = self._pin
        fid = self._ids.get(frame)
        if fid is None:
            fid = self.frame_id(frame)  # raises ConfigError
        q = q_rad if type(q_rad) is np.ndarray and q_rad.dtype is _F64 else np.asarray(q_rad, dtype=np.float64)
        key = q.tobytes()
        if key != self._fk_q:
            self._fk_q = None  # until the placements are those of q (a bad q raises below)
            pin.forwardKinematics(self.model, self._fk_data, q)
            self._fk_q = key
        oMf = pin.updateFramePlacement(self.model, self._fk_data, fid)
        return (self._oMbase_inv * oMf).homogeneous

    def jacobian(self, q_rad: np.ndarray, frame: str = "tool0") -> np.ndarray:
        """6x6 Jacobian of ``frame``'s origin, [linear; angular], both expressed in the base frame
        (Pinocchio's LOCAL_WORLD_ALIGNED rotated from base_link into base)."""
        pin = self._pin
        fid = self.frame_id(frame)
        J = pin.computeFrameJacobian(self.model, self.data, np.asarray(q_rad, dtype=np.float64), fid,
                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        R = self._oMbase_inv.rotation
        out = np.empty((6, 6))
        out[:3] = R @ J[:3]
        out[3:] = R @ J[3:]
        return out

    def ik(
        self,
        T_base_target: np.ndarray,
        q0_rad: np.ndarray,
        frame: str = "tool0",
        *,
        tol_m: float = 1e-6,
        tol_rad: float = 1e-6,
        max_iter: int = 200,
        damping: float = 1e-4,
        max_step_rad: float = 0.5,
    ) -> IkResult:
        """Damped-least-squares IK from ``q0_rad`` for ``T_base_<frame>`` = target.

        Joint limits are enforced by clamping every iterate. ``success`` is False (with a
        message) when the target is not reached within ``max_iter``: unreachable or singular.
        """
        pin = self._pin
        fid = self.frame_id(frame)
        T = np.asarray(T_base_target, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            return IkResult(np.asarray(q0_rad, float).copy(), False, 0, np.inf, np.inf, "target not a finite 4x4")
        oMdes = self._oMbase * pin.SE3(T[:3, :3], T[:3, 3])
        q = np.minimum(np.maximum(np.asarray(q0_rad, dtype=np.float64), self.q_min_rad), self.q_max_rad)
        model, data = self.model, self.data
        tol_m2, tol_rad2 = tol_m * tol_m, tol_rad * tol_rad
        damp_eye = self._damp_eye.get(damping)
        if damp_eye is None:
            damp_eye = self._damp_eye[damping] = damping * np.eye(6)
        local = pin.ReferenceFrame.LOCAL
        err = np.full(6, np.inf)
        for it in range(1, max_iter + 1):
            # one pass computes the placements and the joint Jacobians at q
            pin.computeJointJacobians(model, data, q)
            oMf = pin.updateFramePlacement(model, data, fid)
            iMd = oMf.actInv(oMdes)
            err = pin.log6(iMd).vector  # in the local frame
            e_lin, e_ang = err[:3], err[3:]
            if e_lin @ e_lin < tol_m2 and e_ang @ e_ang < tol_rad2:
                return IkResult(q, True, it, float(np.sqrt(e_lin @ e_lin)), float(np.sqrt(e_ang @ e_ang)))
            J = pin.getFrameJacobian(model, data, fid, local)
            J = -pin.Jlog6(iMd.inverse()) @ J
            v = -J.T @ self._llt(J @ J.T + damp_eye).solve(err)  # SPD: Cholesky
            n = float(np.sqrt(v @ v))
            if n > max_step_rad:
                v *= max_step_rad / n
            # all six UR10 joints are revolute with limits: integrate(q, v) == q + v
            q = np.minimum(np.maximum(q + v, self.q_min_rad), self.q_max_rad)
        return IkResult(q, False, max_iter, float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:])),
                        f"not converged after {max_iter} iterations (unreachable, at a joint limit or singular)")
