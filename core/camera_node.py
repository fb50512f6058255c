"""Camera renderer process for the realtime simulated daemon (``python -m pdlor.camera_node``).

PyBullet's CPU renderer holds the interpreter (and the world) for 20-150 ms per frame, so a
render thread inside the daemon stalls its 500 Hz loop. In realtime simulation the daemon
therefore starts this process instead: it builds its own copy of the simulated world from the
same ``[sim]`` configuration, follows the daemon's ``state/arm`` stream (joint positions) and
renders at ``--rate-hz``, publishing on the daemon's camera keys. Each frame carries the stamp
of the arm state it shows. Limitation: objects moved by contact in the daemon's world (a tool
knocked off the rack) are not mirrored; the rack and tools stand at their configured places.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time

import numpy as np

from pdlor import messages as m

log = logging.getLogger("pdlor.camera_node")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pdlor.camera_node")
    p.add_argument("--robot-id", required=True)
    p.add_argument("--connect", action="append", required=True)
    p.add_argument("--config", help="daemon TOML file (its [sim] table is used)")
    p.add_argument("--rate-hz", type=float, default=30.0)
    p.add_argument("--intrinsics-period-s", type=float, default=1.0)
    p.add_argument("--log-level", default="warning")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    from pdlor.daemon import ZenohSink, load_config
    from pdlor.sim_hardware.world import SimWorld
    from pdlor.transport import open_session

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    sim_cfg = load_config(args.config).sim if args.config else None
    world = SimWorld(sim_cfg)
    cam = world.devices().camera
    assert cam is not None
    cam.activate()
    k = m.keys(args.robot_id)
    session = open_session(listen=(), connect=args.connect)
    sink = ZenohSink(session, k, internal_camera=True)
    latest: list[m.ArmStateMsg | None] = [None]

    def on_state(sample) -> None:  # noqa: ANN001
        try:
            latest[0] = m.decode(sample.payload.to_bytes(), m.MsgType.ARM_STATE)  # type: ignore[assignment]
        except Exception:  # noqa: BLE001 - a bad sample is skipped
            pass

    sub = session.declare_subscriber(k.arm_state, on_state)
    alive = [True]

    def on_alive(sample) -> None:  # noqa: ANN001
        import zenoh

        alive[0] = sample.kind != zenoh.SampleKind.DELETE

    tok = session.liveliness().declare_subscriber(k.alive, on_alive, history=True)
    print("camera node ready", flush=True)
    period = 1.0 / args.rate_hz
    nxt = time.monotonic()
    last_intr = -1e9
    last_tick = -1
    try:
        while not stop.is_set() and alive[0]:
            st = latest[0]
            if st is not None and st.tick != last_tick:
                last_tick = st.tick
                try:
                    world.reset(np.asarray(st.q_rad))
                    frame = cam.read()
                except Exception as e:  # noqa: BLE001
                    log.warning("render: %s", e)
                else:
                    import dataclasses

                    frame = dataclasses.replace(frame, stamp_s=st.stamp_s)
                    now = time.monotonic()
                    with_intr = now - last_intr >= args.intrinsics_period_s
                    if with_intr:
                        last_intr = now
                    sink.frame(frame, with_intr)
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                nxt = time.monotonic()
    finally:
        for d in (sub, tok):
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001
                pass
        sink.undeclare()
        session.close()
        world.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
