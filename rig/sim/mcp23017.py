"""Register-accurate model of the MCP23017 16-bit I2C I/O expander (Microchip DS20001952).

Knows the chip's registers, pins and interrupt logic; what drives its pins (relay mirror
contacts, DRV8833 nFAULT) is connected from outside (:meth:`SimMcp23017.drive_pin` for a
fixed level, :meth:`SimMcp23017.connect_pin` for a part whose level is asked at each access).
"""

from __future__ import annotations

from collections.abc import Callable
from enum import IntEnum

from rig.sim.i2c_bus import I2CNack


class Reg(IntEnum):
    """Register kinds; bank-0 address = 2 * kind + port, bank-1 address = 0x10 * port + kind."""

    IODIR = 0
    IPOL = 1
    GPINTEN = 2
    DEFVAL = 3
    INTCON = 4
    IOCON = 5
    GPPU = 6
    INTF = 7
    INTCAP = 8
    GPIO = 9
    OLAT = 10


# IOCON bits
IOCON_BANK = 0x80
IOCON_MIRROR = 0x40
IOCON_SEQOP = 0x20
IOCON_DISSLW = 0x10
IOCON_HAEN = 0x08
IOCON_ODR = 0x04
IOCON_INTPOL = 0x02
_IOCON_WRITABLE = 0xFE  # bit 0 is unimplemented and reads 0

BANK0_LAST = 0x15
PORT_A = 0
PORT_B = 1


def bank0_address(kind: Reg, port: int) -> int:
    return 2 * int(kind) + port


class SimMcp23017:
    """The chip as its I2C state machine and pins see the world.

    Pointer rules implemented (datasheet 3.2.1 / table 3-3):

    * BANK=0, SEQOP=0 (power-on): the pointer increments after every byte and rolls over
      from 0x15 to 0x00, so one block read returns IODIRA, IODIRB, IPOLA, ...
    * BANK=0, SEQOP=1 (byte mode): the pointer toggles within its A/B pair (GPIOA <-> GPIOB),
      so a long read polls both ports.
    * BANK=1: registers are grouped per port (A at 0x00..0x0A, B at 0x10..0x1A); SEQOP=0
      increments within the port's group and wraps to its start, SEQOP=1 keeps the pointer.

    A pointer byte outside the map is NACKed (the bus turns that into smbus2's EREMOTEIO).
    An input pin with nothing driving it reads its pull-up (1) if GPPU is set, else 0
    (a floating CMOS input is undefined; 0 makes an unconfigured active-low line look
    asserted, which is the failure a test should see).
    """

    def __init__(self) -> None:
        self._driven: list[list[bool | None]] = [[None] * 8, [None] * 8]
        self._sources: dict[tuple[int, int], Callable[[], bool | None]] = {}
        self.power_on_reset()

    # -- power and reset --------------------------------------------------------------
    def power_on_reset(self) -> None:
        self._regs: list[list[int]] = [[0] * 11, [0] * 11]
        for port in (PORT_A, PORT_B):
            self._regs[port][Reg.IODIR] = 0xFF
        self._pointer = 0
        self._last_pins = [self._pin_levels(PORT_A), self._pin_levels(PORT_B)]

    # -- pins, as the rest of the board sees them -------------------------------------
    def drive_pin(self, port: int, pin: int, level: bool | None) -> None:
        """An external part drives a pin high/low, or releases it (``None``: open drain off)."""
        self._sources.pop((port, pin), None)
        self._driven[port][pin] = level
        self._sample_inputs(port)

    def connect_pin(self, port: int, pin: int, source: Callable[[], bool | None]) -> None:
        """Wire a part to a pin: ``source()`` gives its level (None: released) when asked, so
        a line that changes between physics steps reads exactly right at any instant."""
        self._sources[(port, pin)] = source
        self._sample_inputs(port)

    def sample_inputs(self) -> None:
        """Re-evaluate connected lines for interrupt-on-change (the board's physics tick)."""
        self._sample_inputs(PORT_A)
        self._sample_inputs(PORT_B)

    def pin_output(self, port: int, pin: int) -> bool | None:
        """The level the chip drives on an output pin, ``None`` if the pin is an input."""
        if self._regs[port][Reg.IODIR] >> pin & 1:
            return None
        return bool(self._regs[port][Reg.OLAT] >> pin & 1)

    def _pin_levels(self, port: int) -> int:
        regs = self._regs[port]
        iodir = regs[Reg.IODIR]
        # Outputs show their latch, undriven inputs their pull-up (or 0 when floating).
        levels = (regs[Reg.OLAT] & ~iodir | regs[Reg.GPPU] & iodir) & 0xFF
        driven = self._driven[port]
        for pin in range(8):
            bit = 1 << pin
            if not iodir & bit:
                continue
            source = self._sources.get((port, pin))
            level = source() if source is not None else driven[pin]
            if level is True:
                levels |= bit
            elif level is False:
                levels &= ~bit
        return levels

    def _gpio_value(self, port: int) -> int:
        regs = self._regs[port]
        # IPOL inverts inputs only; output pins read back their latch.
        return self._pin_levels(port) ^ (regs[Reg.IPOL] & regs[Reg.IODIR])

    def _sample_inputs(self, port: int) -> None:
        """Interrupt-on-change logic, run whenever a pin level might have changed."""
        regs = self._regs[port]
        if not regs[Reg.GPINTEN] & regs[Reg.IODIR]:
            return  # no pin can interrupt; GPINTEN writes resynchronise the reference
        now = self._pin_levels(port)
        previous = self._last_pins[port]
        self._last_pins[port] = now
        if regs[Reg.INTF]:
            return  # INTCAP holds the first event until the port is read
        enabled = regs[Reg.GPINTEN] & regs[Reg.IODIR]
        compare_defval = regs[Reg.INTCON]
        # INTCON=1 compares with DEFVAL (level), INTCON=0 with the previous value (change)
        reference = (regs[Reg.DEFVAL] & compare_defval) | (previous & ~compare_defval)
        firing = (now ^ reference) & enabled
        if firing:
            # The datasheet flags the pin that caused the interrupt; when several change in
            # the same instant they all count.
            regs[Reg.INTF] = firing & 0xFF
            regs[Reg.INTCAP] = self._gpio_value(port)

    def _clear_interrupt(self, port: int) -> None:
        regs = self._regs[port]
        regs[Reg.INTF] = 0
        # A DEFVAL comparison that still holds re-asserts at once.
        enabled = regs[Reg.GPINTEN] & regs[Reg.IODIR] & regs[Reg.INTCON]
        firing = (self._pin_levels(port) ^ regs[Reg.DEFVAL]) & enabled
        if firing:
            regs[Reg.INTF] = firing & 0xFF
            regs[Reg.INTCAP] = self._gpio_value(port)

    def interrupt_output(self, port: int) -> bool:
        """Level on INTA (port 0) / INTB (port 1); open drain reads high when inactive."""
        iocon = self._regs[PORT_A][Reg.IOCON]
        if iocon & IOCON_MIRROR:
            active = bool(self._regs[PORT_A][Reg.INTF] or self._regs[PORT_B][Reg.INTF])
        else:
            active = bool(self._regs[port][Reg.INTF])
        if iocon & IOCON_ODR:
            return not active
        return active if iocon & IOCON_INTPOL else not active

    # -- register access --------------------------------------------------------------
    @property
    def _bank1(self) -> bool:
        return bool(self._regs[PORT_A][Reg.IOCON] & IOCON_BANK)

    def _decode(self, address: int) -> tuple[Reg, int] | None:
        if self._bank1:
            port, kind = divmod(address, 0x10)
            if port > 1 or kind > Reg.OLAT:
                return None
            return Reg(kind), port
        if address > BANK0_LAST:
            return None
        kind, port = divmod(address, 2)
        return Reg(kind), port

    def _advance(self) -> None:
        seqop_off = bool(self._regs[PORT_A][Reg.IOCON] & IOCON_SEQOP)
        if self._bank1:
            if not seqop_off:
                base = self._pointer & 0x10
                self._pointer = base | ((self._pointer - base + 1) % (int(Reg.OLAT) + 1))
        elif seqop_off:
            self._pointer ^= 1
        else:
            self._pointer = (self._pointer + 1) % (BANK0_LAST + 1)

    def read_register(self, kind: Reg, port: int) -> int:
        """Register read with the chip's side effects (reading GPIO/INTCAP clears INTF)."""
        regs = self._regs[port]
        if kind == Reg.GPIO:
            value = self._gpio_value(port)
            self._clear_interrupt(port)
            return value
        if kind == Reg.INTCAP:
            value = regs[Reg.INTCAP]
            self._clear_interrupt(port)
            return value
        return regs[kind]

    def write_register(self, kind: Reg, port: int, value: int) -> None:
        regs = self._regs[port]
        if kind in (Reg.INTF, Reg.INTCAP):
            return  # read-only
        if kind == Reg.IOCON:
            # One physical register seen at two addresses.
            self._regs[PORT_A][Reg.IOCON] = self._regs[PORT_B][Reg.IOCON] = value & _IOCON_WRITABLE
            return
        if kind == Reg.GPIO:
            kind = Reg.OLAT  # writing GPIO writes the output latch
        if kind in (Reg.GPINTEN, Reg.IODIR):
            self._last_pins[port] = self._pin_levels(port)  # changes count from now on
        regs[kind] = value
        self._sample_inputs(port)

    def i2c_write(self, data: bytes) -> None:
        self.sample_inputs()
        if not data:
            return
        if self._decode(data[0]) is None:
            raise I2CNack(0)
        self._pointer = data[0]
        for value in data[1:]:
            decoded = self._decode(self._pointer)
            assert decoded is not None
            self.write_register(*decoded, value)
            self._advance()

    def i2c_read(self, length: int) -> bytes:
        self.sample_inputs()
        out = bytearray()
        for _ in range(length):
            decoded = self._decode(self._pointer)
            if decoded is None:  # BANK was changed under the pointer
                self._pointer = 0
                decoded = self._decode(0)
                assert decoded is not None
            out.append(self.read_register(*decoded))
            self._advance()
        return bytes(out)

    # -- ground truth for tests and the bench API --------------------------------------
    def peek(self, kind: Reg, port: int) -> int:
        """A register's value without read side effects (GPIO: what a read would return)."""
        if kind == Reg.GPIO:
            return self._gpio_value(port)
        return self._regs[port][kind]

    def pin_level(self, port: int, pin: int) -> bool:
        return bool(self._pin_levels(port) >> pin & 1)
