"""Simulated I2C bus with smbus2's method names and Linux i2c-dev error behaviour.

Devices attach by 7-bit address and see only byte-level I2C messages (the bytes a master
writes after the address, or a read of N bytes); the bus knows nothing of what any chip is.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Sequence
from typing import Protocol

I2C_SMBUS_BLOCK_MAX = 32  # smbus2's limit for i2c block transfers


class I2CNack(Exception):
    """Raised by a device model to NACK a written byte (unknown register, busy chip)."""

    def __init__(self, byte_index: int) -> None:
        super().__init__(f"device NACKed written byte #{byte_index}")
        self.byte_index = byte_index


class I2CDevice(Protocol):
    """A chip on the bus, seen the way its I2C state machine sees the wire."""

    def i2c_write(self, data: bytes) -> None:
        """The master wrote ``data`` after addressing us (first byte: register pointer)."""
        ...

    def i2c_read(self, length: int) -> bytes:
        """The master clocks out ``length`` bytes from the current register pointer
        (raising :class:`I2CNack` here means the chip did not ACK its address)."""
        ...


def _eremoteio() -> OSError:
    return OSError(errno.EREMOTEIO, os.strerror(errno.EREMOTEIO))


def _check_byte(name: str, value: int) -> None:
    # smbus2 would silently truncate through ctypes; a simulator should catch the bug instead.
    if not isinstance(value, int) or not 0 <= value <= 0xFF:
        raise ValueError(f"{name} must be an integer 0..255, got {value!r}")


class SimI2CBus:
    """An :class:`firmware_ref.hal.I2CBus` whose far end is a set of device models.

    An address with no device (or one told to stop ACKing) raises
    ``OSError(EREMOTEIO)`` exactly as smbus2 does on Linux; block transfers over 32 bytes
    raise smbus2's ``ValueError``; addresses above 0x7F raise ``OSError(EINVAL)`` (the
    kernel's answer to I2C_SLAVE with a 10-bit address on a 7-bit adapter).
    """

    def __init__(self) -> None:
        self._devices: dict[int, I2CDevice] = {}
        self._nack_forever: set[int] = set()
        self._nack_count: dict[int, int] = {}
        self.sda_stuck_low = False
        self.transactions: dict[int, int] = {}

    # -- topology ---------------------------------------------------------------------
    def attach(self, address: int, device: I2CDevice) -> None:
        self._check_address(address)
        if address in self._devices:
            raise ValueError(f"I2C address 0x{address:02x} is already taken on this bus")
        self._devices[address] = device

    def detach(self, address: int) -> None:
        self._devices.pop(address, None)

    def device(self, address: int) -> I2CDevice | None:
        return self._devices.get(address)

    # -- fault injection --------------------------------------------------------------
    def inject_nack(self, address: int, transactions: int | None = None) -> None:
        """Make ``address`` stop ACKing: for the next ``transactions`` transfers, or until
        :meth:`clear_nack` when ``None``."""
        if transactions is None:
            self._nack_forever.add(address)
        elif transactions > 0:
            self._nack_count[address] = transactions
        else:
            raise ValueError(f"transactions must be positive or None, got {transactions}")

    def clear_nack(self, address: int | None = None) -> None:
        if address is None:
            self._nack_forever.clear()
            self._nack_count.clear()
        else:
            self._nack_forever.discard(address)
            self._nack_count.pop(address, None)

    # -- the transaction primitives ---------------------------------------------------
    @staticmethod
    def _check_address(address: int) -> None:
        if not isinstance(address, int) or not 0 <= address <= 0x7F:
            raise OSError(errno.EINVAL, os.strerror(errno.EINVAL))

    def _select(self, address: int) -> I2CDevice:
        self._check_address(address)
        if self.sda_stuck_low:
            # A slave holding SDA low: the adapter cannot even generate START.
            raise OSError(errno.ETIMEDOUT, os.strerror(errno.ETIMEDOUT))
        device = self._devices.get(address)
        if device is None or address in self._nack_forever:
            raise _eremoteio()
        left = self._nack_count.get(address)
        if left is not None:
            if left <= 1:
                del self._nack_count[address]
            else:
                self._nack_count[address] = left - 1
            raise _eremoteio()
        self.transactions[address] = self.transactions.get(address, 0) + 1
        return device

    @staticmethod
    def _write(device: I2CDevice, data: bytes) -> None:
        try:
            device.i2c_write(data)
        except I2CNack:
            raise _eremoteio() from None

    @staticmethod
    def _read(device: I2CDevice, length: int) -> bytes:
        try:
            data = device.i2c_read(length)
        except I2CNack:
            raise _eremoteio() from None
        if len(data) != length:
            raise AssertionError(f"device model returned {len(data)} bytes for {length}")
        return data

    def _write_then_read(self, address: int, register: int, length: int) -> bytes:
        _check_byte("register", register)
        device = self._select(address)
        self._write(device, bytes([register]))
        return self._read(device, length)

    # -- smbus2 API -------------------------------------------------------------------
    def read_byte(self, i2c_addr: int) -> int:
        return self._read(self._select(i2c_addr), 1)[0]

    def write_byte(self, i2c_addr: int, value: int) -> None:
        _check_byte("value", value)
        self._write(self._select(i2c_addr), bytes([value]))

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        return self._write_then_read(i2c_addr, register, 1)[0]

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        _check_byte("register", register)
        _check_byte("value", value)
        self._write(self._select(i2c_addr), bytes([register, value]))

    def read_word_data(self, i2c_addr: int, register: int) -> int:
        lo, hi = self._write_then_read(i2c_addr, register, 2)
        return lo | (hi << 8)  # SMBus words are little-endian on the wire

    def write_word_data(self, i2c_addr: int, register: int, value: int) -> None:
        _check_byte("register", register)
        if not isinstance(value, int) or not 0 <= value <= 0xFFFF:
            raise ValueError(f"value must be an integer 0..65535, got {value!r}")
        self._write(self._select(i2c_addr), bytes([register, value & 0xFF, value >> 8]))

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        if length > I2C_SMBUS_BLOCK_MAX:
            raise ValueError(f"Desired block length over {I2C_SMBUS_BLOCK_MAX} bytes")
        if length < 0:
            raise ValueError(f"block length must not be negative, got {length}")
        return list(self._write_then_read(i2c_addr, register, length))

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int]) -> None:
        if len(data) > I2C_SMBUS_BLOCK_MAX:
            raise ValueError(f"Data length cannot exceed {I2C_SMBUS_BLOCK_MAX} bytes")
        _check_byte("register", register)
        for value in data:
            _check_byte("data byte", value)
        self._write(self._select(i2c_addr), bytes([register, *data]))
