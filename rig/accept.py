"""A listening TCP socket whose ``accept()`` survives running out of file descriptors.

Every TCP listener of the emulator (bench API, ROM loader, captive portal) goes through it. A
full descriptor table (EMFILE/ENFILE) or kernel memory shortage (ENOBUFS/ENOMEM) is not the
listener's fault and must not end its thread: the listener steps out of its selector for
``backoff_s`` (the pending connection stays in the kernel's backlog, so select would otherwise
report it readable in a busy loop) and comes back by itself, when something may have closed.
"""

from __future__ import annotations

import errno
import logging
import selectors
import socket
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

# errno values meaning "no resources right now", not "this connection is bad"
EXHAUSTED = frozenset({errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM})
BACKOFF_S = 0.1


class GuardedListener:
    """Wraps a non-blocking listening socket registered in ``selector`` with ``data``.

    Call :meth:`accept` when the selector says it is readable and :meth:`tick` every loop
    iteration (it puts the listener back after a back-off); :meth:`timeout` bounds the
    loop's select timeout so that happens on time. ``enabled`` lets an owner take the
    listener out of the selector on purpose (the ROM port serves one client at a time).
    """

    def __init__(
        self,
        sock: socket.socket,
        selector: selectors.BaseSelector,
        data: Any,
        *,
        name: str,
        backoff_s: float = BACKOFF_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.sock = sock
        self.name = name
        self._selector = selector
        self._data = data
        self._backoff_s = backoff_s
        self._clock = clock
        self._enabled = True
        self._paused_until: float | None = None
        self._registered = False
        self.exhausted = 0  # accept() calls that found no descriptor (or memory) free
        self._sync()

    @property
    def enabled(self) -> bool:
        return self._enabled

    @enabled.setter
    def enabled(self, value: bool) -> None:
        self._enabled = value
        self._sync()

    @property
    def paused(self) -> bool:
        return self._paused_until is not None

    def _sync(self) -> None:
        want = self._enabled and self._paused_until is None
        if want and not self._registered:
            self._selector.register(self.sock, selectors.EVENT_READ, self._data)
        elif not want and self._registered:
            self._selector.unregister(self.sock)
        self._registered = want

    def accept(self) -> socket.socket | None:
        """The next connection, or None (nothing pending, aborted, or no descriptor free)."""
        try:
            conn, _ = self.sock.accept()
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            if exc.errno in EXHAUSTED:
                self.exhausted += 1
                if self.exhausted & (self.exhausted - 1) == 0:  # 1st, 2nd, 4th, 8th, ...
                    log.warning(
                        "%s: cannot accept a connection (%s, %d times); backing off %.0f ms",
                        self.name, exc.strerror, self.exhausted, self._backoff_s * 1000,
                    )
                self._paused_until = self._clock() + self._backoff_s
                self._sync()
            # ECONNABORTED and friends: that one connection is gone, the listener is fine
            return None
        return conn

    def tick(self) -> None:
        if self._paused_until is not None and self._clock() >= self._paused_until:
            self._paused_until = None
            self._sync()

    def timeout(self, default: float) -> float:
        if self._paused_until is None:
            return default
        return max(0.0, min(default, self._paused_until - self._clock()))

    def close(self) -> None:
        if self._registered:
            self._selector.unregister(self.sock)
            self._registered = False
        self.sock.close()
