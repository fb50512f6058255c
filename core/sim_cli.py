"""``pdlor sim <device>``: run one simulated device on its own, behind its vendor protocol."""

from __future__ import annotations

import importlib
import sys

DEVICES = {
    "ur10": ("pdlor.sim_hardware.ur10_controller", "simulated UR10 controller: RTDE 30004, dashboard 29999, script 30003"),
    "ati": ("pdlor.sim_hardware.ati_sim", "simulated ATI F/T sensor answering NETCANOEM on a CAN bus"),
    "robot": ("pdlor.sim_hardware.robot_sim", "the whole cell over one physics world: UR10 (RTDE), ATI F/T "
              "(CAN over Zenoh), camera frames (Zenoh), for --hardware hil"),
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in DEVICES:
        print("usage: pdlor sim <device> [options]\n\ndevices:")
        for name, (_, helptext) in DEVICES.items():
            print(f"  {name:<6} {helptext}")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    return int(importlib.import_module(DEVICES[argv[0]][0]).main(argv[1:]) or 0)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
