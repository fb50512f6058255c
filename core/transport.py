"""Zenoh session set-up, shared by the daemon, the client, the CAN-over-Zenoh bus and tests.

Sessions are real Zenoh peers. Multicast scouting is off; endpoints are explicit, loopback by
default, so nothing leaves the machine unless the user asks for it.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_ENDPOINT_RE = re.compile(r"(?P<proto>[a-z0-9-]+)/(?P<addr>[^#?]+)(?P<rest>[#?].*)?")


def check_endpoint(endpoint: str, what: str = "endpoint") -> str:
    """``endpoint`` if it reads as a Zenoh locator (``tcp/127.0.0.1:7447``, ``tcp/[::1]:7447``,
    ``udp/host:port``, ``unixsock-stream/path``...); ConfigError naming it otherwise, so a typo
    is refused before Zenoh's parser answers with a Rust source path."""
    from pdlor.errors import ConfigError

    m = _ENDPOINT_RE.fullmatch(endpoint) if isinstance(endpoint, str) else None
    if m is None:
        raise ConfigError(f"{what} {endpoint!r} is not a Zenoh endpoint such as {DEFAULT_ENDPOINT!r}")
    if m["proto"] in _IP_PROTOCOLS:
        host, sep, port = m["addr"].rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ConfigError(f"{what} {endpoint!r}: expected {m['proto']}/<host>:<port 0-65535>")
    return endpoint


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
