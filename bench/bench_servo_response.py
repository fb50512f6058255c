"""How the simulated UR10 follows a streamed servo target: gain, phase and lag per frequency.

A sine of ``--amplitude-rad`` on one joint is streamed with ``servo_joint`` every 2 ms (the
daemon's tick) for 1 s; the joint's measured position over the last half second is compared
with the target at the sine's frequency (one-bin Fourier transform). This is the command path
behind the daemon's admittance (the simulated UR's servo set-point filter, then PyBullet's joint
motors); its lag at the contact mode's 50-60 Hz is what the admittance's damping floor has to
cover (``pdlor.control.admittance``). Above ``servo_accel_limit_rad_s2`` (amplitude x (2 pi f)^2)
the set-point filter saturates and the phase falls behind.

``--smoother SCALE`` puts the pipeline's ruckig stream follower in front (``JointSmoother.track``
with the UR10's acceleration and jerk limits times SCALE; the daemon env backend runs 10): the
daemon's whole path from the IK solution to the joint. It prints the follower's own lag (its
output against the sine) and the lag of the joint against the sine.

    .venv/bin/python bench/bench_servo_response.py [--amplitude-rad 2e-5] [--joints 1,4]
        [--servo-accel-limit-rad-s2 15] [--smoother 10] [--stream-horizon-s 0.010]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--amplitude-rad", type=float, default=2e-5)
    p.add_argument("--joints", default="1,4")
    p.add_argument("--frequencies-hz", default="10,30,50,60,80,120")
    p.add_argument("--servo-accel-limit-rad-s2", type=float, default=None, help="[sim] servo_accel_limit_rad_s2")
    p.add_argument("--smoother", type=float, default=None, metavar="SCALE",
                   help="stream the sine through the pipeline's ruckig follower first, UR10 limits x SCALE")
    p.add_argument("--stream-horizon-s", type=float, default=None, help="with --smoother: its stream_horizon_s")
    a = p.parse_args()
    if a.smoother is not None and not a.smoother >= 1.0:
        p.error("--smoother: a scale of at least 1")
    if a.stream_horizon_s is not None and a.smoother is None:
        p.error("--stream-horizon-s needs --smoother")
    freqs = [float(s) for s in a.frequencies_hz.split(",")]
    if any(not 0.0 < f < 250.0 for f in freqs):
        p.error("--frequencies-hz: each in (0, 250) Hz, below the Nyquist frequency of the 2 ms target stream")

    from pdlor.sim_hardware.world import SimWorld, SimWorldConfig

    cfg = SimWorldConfig()
    if a.servo_accel_limit_rad_s2 is not None:
        cfg = dataclasses.replace(cfg, servo_accel_limit_rad_s2=a.servo_accel_limit_rad_s2)
    dt = 0.002
    amp = a.amplitude_rad
    print(f"simulated UR10 servo response, amplitude {amp:g} rad, target every {dt * 1e3:g} ms, servo "
          f"acceleration limit {cfg.servo_accel_limit_rad_s2:g} rad/s^2")
    smoother_cfg = None
    if a.smoother is not None:
        from pdlor.control.smoothing import (
            UR10_SMOOTH_A_MAX_RAD_S2,
            UR10_SMOOTH_J_MAX_RAD_S3,
            SmootherConfig,
        )

        smoother_cfg = SmootherConfig(dt_s=dt, a_max_rad_s2=tuple(a.smoother * v for v in UR10_SMOOTH_A_MAX_RAD_S2),
                                      j_max_rad_s3=tuple(a.smoother * v for v in UR10_SMOOTH_J_MAX_RAD_S3),
                                      **({} if a.stream_horizon_s is None else {"stream_horizon_s": a.stream_horizon_s}))
        print(f"  through the ruckig stream follower first: UR10 limits x {a.smoother:g}, horizon "
              f"{smoother_cfg.stream_horizon_s * 1e3:g} ms")
    with SimWorld(cfg) as w:
        arm = w.devices().arm
        arm.configure()
        arm.activate()
        w.step(200)
        q0, _ = w.joint_state()
        n = int(round(1.0 / dt))
        for j in (int(s) for s in a.joints.split(",")):
            for f in freqs:
                meas, cmd, sent = [], [], []
                smoother = None
                if smoother_cfg is not None:
                    from pdlor.control.smoothing import JointSmoother

                    smoother = JointSmoother(smoother_cfg)
                    smoother.reset(q0, np.zeros(6))
                for k in range(n):
                    qc = q0.copy()
                    qc[j] += amp * np.sin(2.0 * np.pi * f * k * dt)
                    qs = qc if smoother is None else smoother.track(qc)[0]
                    arm.servo_joint(qs)
                    w.step(int(round(dt / w.physics_dt_s)))
                    meas.append(w.joint_state()[0][j] - q0[j])
                    cmd.append(qc[j] - q0[j])
                    sent.append(qs[j] - q0[j])
                t = np.arange(n // 2, n) * dt
                z = np.exp(-2j * np.pi * f * t)
                c = np.asarray(cmd[n // 2:]) @ z
                H = (np.asarray(meas[n // 2:]) @ z) / c
                phase = float(np.angle(H))
                sat = " (set-point filter saturated)" if amp * (2 * np.pi * f) ** 2 > cfg.servo_accel_limit_rad_s2 else ""
                follower = ""
                if smoother is not None:
                    Hs = (np.asarray(sent[n // 2:]) @ z) / c
                    follower = (f"  (follower: gain {abs(Hs):.3f}, lag "
                                f"{-float(np.angle(Hs)) / (2 * np.pi * f) * 1e3:5.2f} ms)")
                print(f"  joint {j} {f:5.0f} Hz: gain {abs(H):.3f}  phase {np.degrees(phase):7.1f} deg  "
                      f"lag {-phase / (2 * np.pi * f) * 1e3:5.2f} ms{sat}{follower}")
                arm.servo_joint(q0)
                w.step(400)


if __name__ == "__main__":
    main()
