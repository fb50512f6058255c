"""Zenoh session set-up, shared by the daemon, the client, the CAN-over-Zenoh bus and tests.

Sessions are real Zenoh peers. Multicast scouting is off; endpoints are explicit, loopback by
default, so nothing leaves the machine unless the user asks for it.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def zenoh_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    mode: str = "peer",
    shared_memory: bool = True,
):
    """A ``zenoh.Config``: ``mode`` peer or client, multicast and gossip scouting off, only the
    given endpoints (an empty ``listen`` means: listen nowhere, only connect)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("transport/shared_memory/enabled", "true" if shared_memory else "false")
    return conf


def open_session(listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer",
                 shared_memory: bool = True):
    """Open a Zenoh session with :func:`zenoh_config`."""
    import zenoh

    return zenoh.open(zenoh_config(listen, connect, mode, shared_memory))
