"""Clocks. Only the daemon loop paces time; everything else is handed a clock.

``WallClock`` follows the monotonic wall clock. ``SteppedClock`` is advanced explicitly (lockstep
training): simulated time moves only when somebody calls :meth:`SteppedClock.advance`.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now_s(self) -> float: ...


class WallClock:
    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now_s(self) -> float:
        return time.monotonic() - self._t0


class SteppedClock:
    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)

    def now_s(self) -> float:
        return self._t

    def advance(self, dt_s: float) -> float:
        if not dt_s >= 0.0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s}")
        self._t += dt_s
        return self._t
