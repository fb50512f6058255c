"""Which client may step and reset a lockstep world.

A lockstep daemon's world moves only when a client steps it, so two learners stepping one
daemon interleave their episodes and corrupt both, without an error anywhere. The daemon
therefore lets one client at a time **hold** the world:

* the first client that steps or resets the world holds it;
* while the holder is connected (its ``pdlor/<robot>/clients/<id>`` liveliness token lives),
  another client's steps and resets are refused (``ERROR_REPLY`` ``HELD``);
* once the holder's token is gone (it closed its client, its process died, or Zenoh's lease
  on its session expired), the next client to step takes the world over;
* a request without a client id (0: a raw Zenoh tool) is served only while no connected client
  holds the world, and never holds it.

A client that closes and a new one that steps at once race: the new one's request may come
before the old one's token is withdrawn. The check then waits up to ``handover_wait_s`` for
the holder to leave before it refuses.

Commands on ``cmd/*`` carry no client id and are not gated; only the world's clock is.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

log = logging.getLogger(__name__)


class WorldLease:
    """The lockstep world's holder, and the clients whose liveliness tokens live.

    :meth:`client_appeared` and :meth:`client_left` are called from Zenoh's liveliness
    subscriber (any thread); :meth:`admit` from the thread that serves the requests."""

    def __init__(self, handover_wait_s: float = 0.25) -> None:
        self.handover_wait_s = float(handover_wait_s)
        self._cond = threading.Condition()
        self._alive: set[int] = set()
        self.holder: int | None = None
        self.refused = 0
        """Requests refused because another connected client held the world."""
        self.handovers = 0
        """Times the world passed to a new client after its holder had gone."""

    def client_appeared(self, client_id: int) -> None:
        with self._cond:
            self._alive.add(client_id)

    def client_left(self, client_id: int) -> None:
        with self._cond:
            self._alive.discard(client_id)
            self._cond.notify_all()

    def connected(self, client_id: int) -> bool:
        with self._cond:
            return client_id in self._alive

    def admit(self, client_id: int, what: str) -> str | None:
        """None when ``client_id`` may run ``what`` (a step or a reset) on the world, holding
        it from now on (unless 0); otherwise the reason for refusing it."""
        holder = self.holder
        if client_id != 0 and client_id == holder:
            return None
        with self._cond:
            if self.holder is not None and self.holder in self._alive:
                end = time.monotonic() + self.handover_wait_s
                while self.holder in self._alive:
                    left = end - time.monotonic()
                    if left <= 0.0:
                        break
                    self._cond.wait(left)
            holder = self.holder
            if holder is not None and holder in self._alive:
                self.refused += 1
                who = f"client {client_id:016x}" if client_id else "a request without a client id"
                return (f"{what} refused for {who}: the lockstep world is held by client {holder:016x}, "
                        "which is still connected (one client at a time steps a lockstep daemon; close "
                        "that client, or give this one its own daemon)")
            if client_id == 0:
                if holder is not None:
                    log.info("lockstep world released: its holder %016x has gone", holder)
                    self.holder = None
                return None
            if holder is not None:
                self.handovers += 1
                log.info("lockstep world taken over by client %016x: its holder %016x has gone", client_id, holder)
            self.holder = client_id
            return None

    def summary(self) -> dict[str, Any]:
        with self._cond:
            return {"holder": None if self.holder is None else f"{self.holder:016x}",
                    "holder_connected": self.holder is not None and self.holder in self._alive,
                    "clients_connected": len(self._alive), "refused": self.refused, "handovers": self.handovers}
