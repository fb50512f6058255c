"""A small threaded TCP server: one listener thread, one thread per connection.

Shared by the simulated UR controller's servers (dashboard 29999, script port 30003, RTDE
30004). Subclasses implement :meth:`ThreadedTcpServer._serve`; the base tracks every open
socket so :meth:`stop` can close them all, and closes each one when ``_serve`` returns.

The listener survives what a hostile or careless client can do to it: a failed ``accept``
(out of file descriptors, a connection reset before it was taken) is logged and retried after
a short pause instead of ending the accept thread, and at most ``max_connections`` connections
are served at once (more are closed as soon as they are accepted, logged and counted in
``refused_connections``), so one client cannot use up the process's file descriptors.
"""

from __future__ import annotations

import errno
import logging
import socket
import threading
import time

log = logging.getLogger(__name__)

_TRANSIENT_ACCEPT_ERRORS = frozenset({errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM,
                                      errno.ECONNABORTED, errno.EPROTO, errno.EPERM, errno.EAGAIN})
"""accept() errors that say nothing about the listener itself: retry after a pause."""


class ThreadedTcpServer:
    backlog = 8
    thread_name = "tcp"
    max_connections = 64
    """Connections served at once; more are closed on accept (a UR serves a handful)."""
    accept_retry_s = 0.05
    """Pause after a failed accept before the next try."""

    def __init__(self, host: str, port: int) -> None:
        self.host = host
        self.port = port
        self._listener: socket.socket | None = None
        self._running = False
        self._threads: list[threading.Thread] = []
        self._socks: set[socket.socket] = set()
        self._lock = threading.Lock()
        self.refused_connections = 0
        self.accept_errors = 0

    def start(self) -> None:
        """Bind (port 0 picks a free one; ``self.port`` then holds it) and start accepting."""
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((self.host, self.port))
        except OSError:
            s.close()
            raise
        s.listen(self.backlog)
        self.port = s.getsockname()[1]
        self._listener = s
        self._running = True
        t = threading.Thread(target=self._accept_loop, name=f"{self.thread_name}:{self.port}", daemon=True)
        self._threads.append(t)
        t.start()

    def stop(self) -> None:
        """Close the listener and every connection, then join the threads (2 s each at most)."""
        self._running = False
        if self._listener is not None:
            try:
                self._listener.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._listener.close()
        with self._lock:
            socks = list(self._socks)
        for s in socks:
            _close(s)
        for t in list(self._threads):
            if t is not threading.current_thread():
                t.join(2.0)

    def _accept_loop(self) -> None:
        assert self._listener is not None
        while self._running:
            try:
                sock, addr = self._listener.accept()
            except OSError as e:
                if not self._running or e.errno not in _TRANSIENT_ACCEPT_ERRORS:
                    return  # the listener was closed (stop) or is broken
                self.accept_errors += 1
                if self.accept_errors <= 10 or self.accept_errors % 1000 == 0:
                    log.warning("%s:%d: accept failed (%s), retrying in %.0f ms", self.thread_name, self.port,
                                e, 1000 * self.accept_retry_s)
                time.sleep(self.accept_retry_s)
                continue
            with self._lock:
                full = len(self._socks) >= self.max_connections
                if not full:
                    self._socks.add(sock)
            if full:
                self.refused_connections += 1
                if self.refused_connections <= 10 or self.refused_connections % 1000 == 0:
                    log.warning("%s:%d: refused a connection from %s:%d: %d connections open already",
                                self.thread_name, self.port, addr[0], addr[1], self.max_connections)
                _close(sock)
                continue
            t = threading.Thread(target=self._run_connection, args=(sock, addr),
                                 name=f"{self.thread_name}-conn", daemon=True)
            self._threads = [x for x in self._threads if x.is_alive()] + [t]
            t.start()

    def _run_connection(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        try:
            self._serve(sock, addr)
        except OSError:
            pass
        finally:
            with self._lock:
                self._socks.discard(sock)
            _close(sock)

    def _serve(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        """Handle one connection until it ends (OSError is treated as the peer going away)."""
        raise NotImplementedError


def _close(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        sock.close()
    except OSError:
        pass
