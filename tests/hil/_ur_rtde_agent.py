"""A separate process that drives SDU's unmodified ur_rtde on behalf of a test.

Why a process: ur_rtde's constructors hold Python's GIL while they talk to the controller, so
a client in the same process as the (Python) simulated controller deadlocks. The test keeps the
controller and its physics in-process (so it can check the world directly) and sends this agent
one JSON object per line on stdin; the agent answers one JSON line per request on stdout:

    {"op": "recv", "name": "r", "host": "127.0.0.5", "args": [...]}   -> RTDEReceiveInterface
    {"op": "ctl", "name": "c", "host": "127.0.0.5", "args": [...]}    -> RTDEControlInterface
    {"op": "io", "name": "io", "host": "127.0.0.5"}                   -> RTDEIOInterface
    {"op": "dash", "name": "d", "host": "127.0.0.5"}                  -> DashboardClient (connected)
    {"op": "call", "name": "c", "method": "moveJ", "args": [...]}      -> {"ok": true, "result": ...}
    {"op": "servo", "name": "c", "q0": [...], "amp": [...], "seconds": 2.0, "hz": 500}
    {"op": "exit"}

Errors come back as {"ok": false, "error": "RuntimeError: ..."}.
"""

from __future__ import annotations

import json
import math
import sys
import time
import traceback


def _jsonable(v: object) -> object:
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "__dict__") or not isinstance(v, (dict,)):
        return repr(v)
    return {str(k): _jsonable(x) for k, x in v.items()}


def main() -> int:
    import dashboard_client
    import rtde_control
    import rtde_io
    import rtde_receive

    objs: dict[str, object] = {}
    for line in sys.stdin:
        req = json.loads(line)
        op = req["op"]
        try:
            if op == "exit":
                print(json.dumps({"ok": True}), flush=True)
                return 0
            if op == "recv":
                objs[req["name"]] = rtde_receive.RTDEReceiveInterface(req["host"], *req.get("args", []))
                result: object = True
            elif op == "ctl":
                objs[req["name"]] = rtde_control.RTDEControlInterface(req["host"], *req.get("args", []))
                result = True
            elif op == "io":
                objs[req["name"]] = rtde_io.RTDEIOInterface(req["host"], *req.get("args", []))
                result = True
            elif op == "dash":
                d = dashboard_client.DashboardClient(req["host"])
                d.connect()
                objs[req["name"]] = d
                result = True
            elif op == "call":
                result = getattr(objs[req["name"]], req["method"])(*req.get("args", []))
            elif op == "servo":
                c = objs[req["name"]]
                q0, amp = req["q0"], req["amp"]
                hz, seconds = req.get("hz", 500.0), req["seconds"]
                n = int(seconds * hz)
                ok = 0
                periods = []
                t_prev = time.perf_counter()
                for i in range(n):
                    t0 = c.initPeriod()
                    s = math.sin(2 * math.pi * 0.5 * i / hz)
                    q = [a + b * s for a, b in zip(q0, amp, strict=True)]
                    ok += bool(c.servoJ(q, 0.0, 0.0, 1.0 / hz, 0.1, 300.0))
                    c.waitPeriod(t0)
                    t = time.perf_counter()
                    periods.append(t - t_prev)
                    t_prev = t
                periods.sort()
                result = {"sent": n, "ok": ok, "last_q": q,
                          "period_p50_s": periods[len(periods) // 2],
                          "period_p99_s": periods[int(len(periods) * 0.99)]}
            else:
                raise ValueError(f"unknown op {op!r}")
            print(json.dumps({"ok": True, "result": _jsonable(result)}), flush=True)
        except Exception as e:  # noqa: BLE001 - report every failure to the test
            print(json.dumps({"ok": False, "error": f"{type(e).__name__}: {e}",
                              "trace": traceback.format_exc(limit=3)}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
