"""WorldLease: one client at a time holds a lockstep world, for as long as its liveliness
token lives (the daemon feeds it Zenoh's token events; here they are called directly)."""

from __future__ import annotations

import threading
import time

from pdlor.world_lease import WorldLease

A, B = 0xA, 0xB


def test_the_first_client_holds_the_world_and_another_connected_one_is_refused() -> None:
    lease = WorldLease(handover_wait_s=0.0)
    lease.client_appeared(A)
    lease.client_appeared(B)
    assert lease.admit(A, "step") is None and lease.holder == A
    why = lease.admit(B, "reset")
    assert why is not None and "reset refused for client 000000000000000b" in why
    assert "held by client 000000000000000a" in why
    assert lease.admit(A, "step") is None  # the holder goes on
    assert lease.holder == A and lease.refused == 1 and lease.handovers == 0


def test_once_the_holder_has_gone_the_next_client_takes_the_world_over() -> None:
    lease = WorldLease(handover_wait_s=0.0)
    lease.client_appeared(A)
    lease.client_appeared(B)
    assert lease.admit(A, "step") is None
    lease.client_left(A)
    assert lease.admit(B, "step") is None and lease.holder == B and lease.handovers == 1
    lease.client_appeared(A)  # back with the same id: B holds the world now
    assert lease.admit(A, "step") is not None


def test_a_holder_whose_token_never_came_does_not_block_others() -> None:
    """A client that died before its token reached the daemon holds nothing."""
    lease = WorldLease(handover_wait_s=0.0)
    assert lease.admit(A, "step") is None
    lease.client_appeared(B)
    assert lease.admit(B, "step") is None and lease.holder == B


def test_a_request_without_a_client_id_is_served_only_while_nobody_connected_holds_the_world() -> None:
    lease = WorldLease(handover_wait_s=0.0)
    assert lease.admit(0, "step") is None and lease.holder is None  # never holds it
    lease.client_appeared(A)
    assert lease.admit(A, "step") is None
    why = lease.admit(0, "step")
    assert why is not None and "a request without a client id" in why
    lease.client_left(A)
    assert lease.admit(0, "step") is None and lease.holder is None  # released, not taken


def test_a_request_during_the_holders_close_waits_for_its_token_to_go() -> None:
    lease = WorldLease(handover_wait_s=2.0)
    lease.client_appeared(A)
    lease.client_appeared(B)
    assert lease.admit(A, "step") is None
    threading.Timer(0.1, lease.client_left, args=(A,)).start()
    t = time.monotonic()
    assert lease.admit(B, "step") is None
    waited = time.monotonic() - t
    assert 0.05 < waited < 1.5 and lease.holder == B


def test_a_live_holder_is_waited_for_at_most_the_handover_wait() -> None:
    lease = WorldLease(handover_wait_s=0.2)
    lease.client_appeared(A)
    lease.client_appeared(B)
    assert lease.admit(A, "step") is None
    t = time.monotonic()
    assert lease.admit(B, "step") is not None
    assert 0.15 < time.monotonic() - t < 1.5
    s = lease.summary()
    assert s == {"holder": "000000000000000a", "holder_connected": True, "clients_connected": 2,
                 "refused": 1, "handovers": 0}
