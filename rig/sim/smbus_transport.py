"""An smbus2.SMBus-compatible transport to simulated I2C chips.

What rig/faultboard.py (and anything else written for smbus2) talks to when its bus is
simulated: the same method names and arguments as ``smbus2.SMBus``, the same ``OSError``
kinds (EREMOTEIO for a NACK, ETIMEDOUT for a stuck bus, EINVAL for a bad address, from
:class:`~rig.sim.i2c_bus.SimI2CBus`; EBADF once closed), each transaction run through
``run`` (for example on an emulated board's thread, so the chips change state only there).
"""

from __future__ import annotations

import errno
import os
from collections.abc import Callable, Sequence
from typing import TypeVar

from rig.sim.i2c_bus import SimI2CBus

T = TypeVar("T")
Runner = Callable[[Callable[[], T]], T]


def _direct(fn: Callable[[], T]) -> T:
    return fn()


class SimSMBus:
    """``smbus2.SMBus(bus)``'s face over a :class:`SimI2CBus`."""

    def __init__(self, bus: SimI2CBus, run: Callable[[Callable[[], object]], object] | None = None
                 ) -> None:
        self._bus = bus
        self._run = run or _direct
        self.fd: int | None = 3  # like smbus2: None once closed

    def _do(self, fn: Callable[[], T]) -> T:
        if self.fd is None:
            raise OSError(errno.EBADF, os.strerror(errno.EBADF))
        try:
            result: T = self._run(fn)  # type: ignore[assignment]
        except TimeoutError:
            # the runner gave up waiting (a busy board thread): the bus timed out, as the
            # kernel reports a transfer that never completed
            raise OSError(errno.ETIMEDOUT, "the simulated bus did not complete the transfer in "
                          "time (board thread busy)") from None
        return result

    def close(self) -> None:
        self.fd = None

    def __enter__(self) -> SimSMBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def read_byte(self, i2c_addr: int) -> int:
        return self._do(lambda: self._bus.read_byte(i2c_addr))

    def write_byte(self, i2c_addr: int, value: int) -> None:
        self._do(lambda: self._bus.write_byte(i2c_addr, value))

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        return self._do(lambda: self._bus.read_byte_data(i2c_addr, register))

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        self._do(lambda: self._bus.write_byte_data(i2c_addr, register, value))

    def read_word_data(self, i2c_addr: int, register: int) -> int:
        return self._do(lambda: self._bus.read_word_data(i2c_addr, register))

    def write_word_data(self, i2c_addr: int, register: int, value: int) -> None:
        self._do(lambda: self._bus.write_word_data(i2c_addr, register, value))

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        return self._do(lambda: self._bus.read_i2c_block_data(i2c_addr, register, length))

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int]) -> None:
        self._do(lambda: self._bus.write_i2c_block_data(i2c_addr, register, data))
