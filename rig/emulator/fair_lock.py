"""The board lock: re-entrant, and handed to the longest waiter when it is released.

CPython's locks are not fair: the board thread releases the lock between two timer runs and
takes it again at once, so a thread waiting for it (the bench supply switch, the ROM loader,
the network host) can stay out for seconds on a busy host. Here a release with waiters queued
leaves the lock to the first of them, and the releasing thread queues behind it."""

from __future__ import annotations

import threading
import time
from collections import deque
from types import TracebackType


class FairRLock:
    """A re-entrant lock with first-come, first-served hand-over (a drop-in for
    :class:`threading.RLock` as a context manager and with acquire/release)."""

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._owner: int | None = None
        self._depth = 0
        self._waiting: deque[int] = deque()  # thread idents, in the order they asked

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        me = threading.get_ident()
        with self._cond:
            if self._owner == me:
                self._depth += 1
                return True
            if self._owner is None and not self._waiting:
                self._owner, self._depth = me, 1
                return True
            if not blocking:
                return False
            deadline = None if timeout < 0 else time.monotonic() + timeout
            self._waiting.append(me)
            try:
                while self._owner is not None or self._waiting[0] != me:
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        return False
                    self._cond.wait(left)
                self._owner, self._depth = me, 1
                return True
            finally:
                self._waiting.remove(me)
                self._cond.notify_all()  # the next in line checks whether it is its turn

    def release(self) -> None:
        with self._cond:
            if self._owner != threading.get_ident():
                raise RuntimeError("cannot release a lock this thread does not hold")
            self._depth -= 1
            if self._depth == 0:
                self._owner = None
                if self._waiting:
                    self._cond.notify_all()

    def __enter__(self) -> bool:
        return self.acquire()

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.release()
