"""A digest of the in-process control loop's state over a fixed command script: equal digests
mean the same arithmetic, bit for bit (for a change meant to be only faster).

The script: four joint moves (position mode, ruckig, the simulated UR's servo, 400 ticks
each), then the admittance controller with a stiffness action and a swaying pose offset
(800 ticks, IK every tick). Every tick's measured q, dq, raw F/T reading and commanded q go
into one SHA-256. Prints the digest (first 16 hex digits) and which modules ran compiled.

    .venv/bin/python bench/bench_state_digest.py
    PDLOR_PURE_PYTHON=1 .venv/bin/python bench/bench_state_digest.py     # the Python source
    bash bench/ab_revisions.sh 91c7193 WORK 1 -- bench/bench_state_digest.py   # two revisions

For a change meant to alter the physics a little, ``--dump-dir DIR`` also saves every tick's
q, dq and F/T reading as ``DIR/<digest>.npz``, and ``--compare A.npz B.npz`` prints how far two
such runs drifted apart (largest joint and F/T differences, by phase):

    bash bench/ab_revisions.sh REV_A REV_B 1 -- bench/bench_state_digest.py --dump-dir /tmp/d
    .venv/bin/python bench/bench_state_digest.py --compare /tmp/d/<A>.npz /tmp/d/<B>.npz
"""

from __future__ import annotations

import argparse
import hashlib
import math
from pathlib import Path

import numpy as np

from pdlor import messages as m
from pdlor.robot_loop import ControlLoop, ListSink, LoopConfig, build_hardware


class _Null(ListSink):
    def arm_state(self, msg) -> None:  # noqa: ANN001
        pass

    def wrench(self, msg) -> None:  # noqa: ANN001
        pass


def compare(a_path: str, b_path: str) -> None:
    a, b = np.load(a_path), np.load(b_path)
    for phase, sl in (("joint moves (ticks 0-1599)", slice(0, 1600)), ("admittance (ticks 1600-2399)", slice(1600, None))):
        dq = np.abs(a["q"][sl] - b["q"][sl]).max()
        dv = np.abs(a["dq"][sl] - b["dq"][sl]).max()
        dw = np.abs(a["ft"][sl] - b["ft"][sl])
        print(f"{phase}: |q| {dq:.3g} rad, |dq| {dv:.3g} rad/s, |F| {dw[:, :3].max():.3g} N, "
              f"|T| {dw[:, 3:].max():.3g} N*m at most")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dump-dir", help="also save every tick's q, dq and F/T reading as DIR/<digest>.npz")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"), help="print how far two dumps drifted apart")
    a = p.parse_args()
    if a.compare:
        compare(*a.compare)
        return
    hw = build_hardware("sim", 500.0, True)
    loop = ControlLoop(hw, _Null(), LoopConfig(lockstep=True))
    loop.start()
    h = hashlib.sha256()
    rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def tick() -> None:
        loop.tick(feed_watchdog=True, publish=False)
        st, out = loop._last_state, loop._last_out  # noqa: SLF001 - what this tick read and sent
        h.update(st.q_rad.tobytes())
        h.update(st.dq_rad_s.tobytes())
        h.update(np.asarray(loop._last_wrench).tobytes())  # noqa: SLF001
        rows.append((st.q_rad.copy(), st.dq_rad_s.copy(), np.asarray(loop._last_wrench, dtype=float).copy()))  # noqa: SLF001
        if out is not None and out.q_cmd_rad is not None:
            h.update(np.asarray(out.q_cmd_rad).tobytes())

    q0 = loop._last_state.q_rad.copy()  # noqa: SLF001
    for rep in range(4):
        loop.submit("cmd/move_joint", m.MoveJoint(q0 + np.array([0.3 * (1 - rep % 2), -0.2 * (rep % 2), 0.1, 0, 0.2, 0])))
        for _ in range(400):
            tick()
    loop.submit("cmd/controller", m.SelectController(m.ControllerMode.ADMITTANCE))
    for k in range(800):
        if k % 10 == 0:
            loop.submit("cmd/stiffness", m.Stiffness(np.full(6, 0.5)))
            loop.submit("cmd/pose_offset", m.PoseOffset(np.array([0.01 * math.sin(math.pi * k * 0.002), 0, 0, 0, 0, 0])))
        tick()
    loop.shutdown()
    hw.close()
    try:
        from pdlor import _native

        native = _native.summary()
    except ImportError:  # a revision from before the compiled tick
        native = "no compiled modules (before pdlor._native)"
    digest = h.hexdigest()[:16]
    print(f"state digest {digest} over 2400 ticks; {native}")
    if a.dump_dir:
        out = Path(a.dump_dir)
        out.mkdir(parents=True, exist_ok=True)
        q, dq, ft = (np.array(c) for c in zip(*rows, strict=True))
        np.savez(out / f"{digest}.npz", q=q, dq=dq, ft=ft)
        print(f"saved {out / (digest + '.npz')}")


if __name__ == "__main__":
    main()
