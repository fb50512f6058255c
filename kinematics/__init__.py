"""pdlor.kinematics: Pinocchio UR10 model, FK, Jacobians, IK and the tool frames."""

from pdlor.kinematics.model import (
    JOINT_NAMES,
    IkResult,
    ToolGeometry,
    UR10Kinematics,
    dh_forward,
    resolved_urdf_path,
    urdf_path,
)

__all__ = ["JOINT_NAMES", "IkResult", "ToolGeometry", "UR10Kinematics", "dh_forward", "resolved_urdf_path", "urdf_path"]
