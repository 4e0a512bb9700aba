"""SimI2CBus: smbus2's method semantics and its Linux error behaviour."""

from __future__ import annotations

import errno

import pytest

from rig.sim.i2c_bus import I2CNack, SimI2CBus


class EchoRegs:
    """A tiny register file with auto-increment, to observe the bus's byte sequences."""

    def __init__(self) -> None:
        self.regs = bytearray(range(64))
        self.ptr = 0
        self.writes: list[bytes] = []

    def i2c_write(self, data: bytes) -> None:
        self.writes.append(data)
        if data and data[0] >= len(self.regs):
            raise I2CNack(0)
        if data:
            self.ptr = data[0]
        for b in data[1:]:
            self.regs[self.ptr] = b
            self.ptr += 1

    def i2c_read(self, length: int) -> bytes:
        out = bytes(self.regs[self.ptr : self.ptr + length])
        self.ptr += length
        return out


@pytest.fixture
def bus_dev() -> tuple[SimI2CBus, EchoRegs]:
    bus = SimI2CBus()
    dev = EchoRegs()
    bus.attach(0x30, dev)
    return bus, dev


def test_unknown_address_raises_eremoteio_like_smbus2() -> None:
    bus = SimI2CBus()
    with pytest.raises(OSError) as info:
        bus.read_byte_data(0x41, 0)
    assert info.value.errno == errno.EREMOTEIO
    assert info.value.strerror == "Remote I/O error"
    for call in (
        lambda: bus.write_byte(0x41, 1),
        lambda: bus.read_word_data(0x41, 0),
        lambda: bus.write_i2c_block_data(0x41, 0, [1, 2]),
    ):
        with pytest.raises(OSError) as info:
            call()
        assert info.value.errno == errno.EREMOTEIO


def test_nacked_register_byte_raises_eremoteio(bus_dev: tuple[SimI2CBus, EchoRegs]) -> None:
    bus, _ = bus_dev
    with pytest.raises(OSError) as info:
        bus.read_byte_data(0x30, 200)
    assert info.value.errno == errno.EREMOTEIO


def test_block_length_over_32_raises_smbus2_valueerror(
    bus_dev: tuple[SimI2CBus, EchoRegs],
) -> None:
    bus, _ = bus_dev
    with pytest.raises(ValueError, match="Desired block length over 32 bytes"):
        bus.read_i2c_block_data(0x30, 0, 33)
    with pytest.raises(ValueError, match="Data length cannot exceed 32 bytes"):
        bus.write_i2c_block_data(0x30, 0, [0] * 33)
    assert len(bus.read_i2c_block_data(0x30, 0, 32)) == 32


def test_word_is_little_endian_on_the_wire(bus_dev: tuple[SimI2CBus, EchoRegs]) -> None:
    bus, dev = bus_dev
    bus.write_word_data(0x30, 4, 0xBEEF)
    assert dev.writes[-1] == bytes([4, 0xEF, 0xBE])
    assert bus.read_word_data(0x30, 4) == 0xBEEF
    assert bus.read_word_data(0x30, 10) == 10 | (11 << 8)


def test_byte_and_block_transfers(bus_dev: tuple[SimI2CBus, EchoRegs]) -> None:
    bus, _ = bus_dev
    bus.write_byte_data(0x30, 3, 0x55)
    assert bus.read_byte_data(0x30, 3) == 0x55
    bus.write_i2c_block_data(0x30, 8, [1, 2, 3])
    assert bus.read_i2c_block_data(0x30, 8, 3) == [1, 2, 3]
    bus.write_byte(0x30, 9)  # pointer only
    assert bus.read_byte(0x30) == 2


def test_out_of_range_arguments(bus_dev: tuple[SimI2CBus, EchoRegs]) -> None:
    bus, _ = bus_dev
    with pytest.raises(OSError) as info:
        bus.read_byte(0x80)
    assert info.value.errno == errno.EINVAL
    with pytest.raises(ValueError):
        bus.write_byte_data(0x30, 0, 256)
    with pytest.raises(ValueError):
        bus.write_word_data(0x30, 0, -1)


def test_injected_nack_counted_and_permanent(bus_dev: tuple[SimI2CBus, EchoRegs]) -> None:
    bus, _ = bus_dev
    bus.inject_nack(0x30, transactions=2)
    for _ in range(2):
        with pytest.raises(OSError):
            bus.read_byte(0x30)
    bus.read_byte(0x30)
    bus.inject_nack(0x30)
    for _ in range(5):
        with pytest.raises(OSError):
            bus.read_byte(0x30)
    bus.clear_nack(0x30)
    bus.read_byte(0x30)


def test_stuck_sda_times_out(bus_dev: tuple[SimI2CBus, EchoRegs]) -> None:
    bus, _ = bus_dev
    bus.sda_stuck_low = True
    with pytest.raises(OSError) as info:
        bus.read_byte(0x30)
    assert info.value.errno == errno.ETIMEDOUT


def test_double_attach_refused() -> None:
    bus = SimI2CBus()
    bus.attach(0x20, EchoRegs())
    with pytest.raises(ValueError, match="already taken"):
        bus.attach(0x20, EchoRegs())
