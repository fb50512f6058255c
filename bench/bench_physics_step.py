"""What one PyBullet step of the cell costs, and what it depends on.

Run: ``.venv/bin/python bench/bench_physics_step.py [--steps 4000]``

Prints the wall time of one ``stepSimulation`` (us, the mean over ``--steps`` steps, best of
three) of the daemon's world with the arm holding still:
* as built, then with the constraint solver's iteration cap at 50, 20 and 10 (it stops early
  when the residual is small, so the cap hardly matters for a free arm);
* the arm's URDF alone in an empty world (6 joints + the tool, one fixed link), held at home:
  as in the world (position motors on the joints, the F/T sensor joint reporting), without the
  sensor, without the motors (what the six joint motors' constraint rows cost), and with
  PyBullet's URDF_MERGE_FIXED_LINKS (the tool folded into wrist 3: the cost of the last fixed
  link). The world keeps it: the F/T sensor is the reaction at the fixed sensor joint.
This bounds the lockstep speed: two steps per 500 Hz tick.
"""

from __future__ import annotations

import argparse
import time

import pybullet as pb

from pdlor.sim_hardware.world import SimWorld, SimWorldConfig, _arm_urdf


def _step_us(cid: int, n: int) -> float:
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(n):
            pb.stepSimulation(physicsClientId=cid)
        best = min(best, (time.perf_counter() - t0) / n * 1e6)
    return best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=4000)
    a = p.parse_args()
    cfg = SimWorldConfig()
    with SimWorld(cfg) as w:
        w.step(200)
        print(f"world as built ({pb.getNumBodies(physicsClientId=w.cid)} bodies, arm "
              f"{pb.getNumJoints(w.arm_id, physicsClientId=w.cid)} links): {_step_us(w.cid, a.steps):.1f} us per step")
        for it in (50, 20, 10):
            pb.setPhysicsEngineParameter(numSolverIterations=it, physicsClientId=w.cid)
            print(f"  solver iterations {it:2d}: {_step_us(w.cid, a.steps):.1f} us")
    urdf, _ = _arm_urdf(cfg)
    inertia = pb.URDF_USE_INERTIA_FROM_FILE
    for name, flags, motors, sensor in (
            ("as in the world: joint motors, F/T sensor joint", inertia, True, True),
            ("no F/T sensor", inertia, True, False),
            ("no joint motors (drives off)", inertia, False, True),
            ("fixed links merged (no sensor joint)", inertia | pb.URDF_MERGE_FIXED_LINKS, True, False)):
        cid = pb.connect(pb.DIRECT)
        try:
            pb.setPhysicsEngineParameter(fixedTimeStep=cfg.physics_dt_s, numSolverIterations=cfg.solver_iterations,
                                         numSubSteps=0, physicsClientId=cid)
            pb.setGravity(0, 0, -cfg.gravity_m_s2, physicsClientId=cid)
            arm = pb.loadURDF(str(urdf), useFixedBase=True, flags=flags, physicsClientId=cid)
            n = pb.getNumJoints(arm, physicsClientId=cid)
            rev = [j for j in range(n) if pb.getJointInfo(arm, j, physicsClientId=cid)[2] == pb.JOINT_REVOLUTE]
            for j in range(n):
                pb.setJointMotorControl2(arm, j, pb.VELOCITY_CONTROL, force=0.0, physicsClientId=cid)
                if sensor and pb.getJointInfo(arm, j, physicsClientId=cid)[1] == b"ft_sensor_joint":
                    pb.enableJointForceTorqueSensor(arm, j, True, physicsClientId=cid)
            for j, qj in zip(rev, cfg.q_home_rad, strict=True):
                pb.resetJointState(arm, j, qj, 0.0, physicsClientId=cid)
            if motors:
                pb.setJointMotorControlArray(arm, rev, pb.POSITION_CONTROL, targetPositions=list(cfg.q_home_rad),
                                             forces=list(cfg.joint_force_limit_nm), physicsClientId=cid)
            for _ in range(200):
                pb.stepSimulation(physicsClientId=cid)
            print(f"arm alone, {name} ({n} links): {_step_us(cid, a.steps):.1f} us per step")
        finally:
            pb.disconnect(cid)


if __name__ == "__main__":
    main()
