"""The real bench's fault board: an MCP23017 on the rig's I2C bus whose outputs override the
DUT's nFAULT lines and relay-feedback (mirror) lines and switch an over-current load.

Same face as the emulator's FaultInjector for the faults a bench can make physically; it
knows the board's wiring (docs/bench-wiring.md) and smbus2, nothing of the DUT's firmware.
"""

from __future__ import annotations

from typing import Any, Protocol

from rig.errors import UserError

FAULTBOARD_ADDR = 0x20
# MCP23017 registers (IOCON.BANK = 0)
IODIRA, IODIRB, OLATA, OLATB = 0x00, 0x01, 0x14, 0x15

# Port A bits (docs/bench-wiring.md): each drives a small N-MOSFET that pulls the DUT line low
NFAULT_FRONT = 0  # pulls DRV8833 #1 nFAULT low (fault active)
NFAULT_REAR = 1  # pulls DRV8833 #2 nFAULT low
K1_MIRROR_FORCE_OPEN = 2  # analog switch opens K1's NC mirror loop (reads "energised")
K1_MIRROR_FORCE_CLOSED = 3  # shorts K1's mirror loop (reads "released")
K2_MIRROR_FORCE_OPEN = 4
K2_MIRROR_FORCE_CLOSED = 5
# Port B bits
LOAD_SWITCH = 0  # high-side load switch: a 1.2 ohm power resistor across the motor supply
# opens a relay contact in series with the DUT's E-stop button loop: exactly a press, seen by
# the hardware coil cut and the GPIO alike (the button itself stays wired and still works)
ESTOP_LOOP_OPEN = 1

RELAY_BITS = {
    # a stuck-open relay: coil energised but mirror still reads released
    ("K1", "stuck_open"): K1_MIRROR_FORCE_CLOSED,
    ("K2", "stuck_open"): K2_MIRROR_FORCE_CLOSED,
    # welded / stuck closed: released but mirror reads energised
    ("K1", "welded"): K1_MIRROR_FORCE_OPEN,
    ("K2", "welded"): K2_MIRROR_FORCE_OPEN,
    ("K1", "stuck_closed"): K1_MIRROR_FORCE_OPEN,
    ("K2", "stuck_closed"): K2_MIRROR_FORCE_OPEN,
}
DRIVER_BITS = {"front": NFAULT_FRONT, "drv0": NFAULT_FRONT, "0": NFAULT_FRONT,
               "rear": NFAULT_REAR, "drv1": NFAULT_REAR, "1": NFAULT_REAR}


class FaultBoardError(UserError):
    """The fault board is missing, not answering, or asked for a fault it cannot make."""


class SMBusLike(Protocol):
    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...

    def read_byte_data(self, i2c_addr: int, register: int) -> int: ...

    def close(self) -> None: ...


class FaultBoard:
    """Drives the fault board's MCP23017; every output starts released (no fault)."""

    def __init__(self, bus: SMBusLike, address: int = FAULTBOARD_ADDR) -> None:
        self.bus = bus
        self.address = address
        self._olat = [0, 0]
        try:
            self.bus.write_byte_data(address, OLATA, 0)
            self.bus.write_byte_data(address, OLATB, 0)
            self.bus.write_byte_data(address, IODIRA, 0)  # all outputs
            self.bus.write_byte_data(address, IODIRB, 0)
        except OSError as exc:
            raise FaultBoardError(
                f"no fault board at I2C 0x{address:02X} ({exc.strerror or exc}); check the "
                "bench wiring (docs/bench-wiring.md) and the faults=i2c-N of --target"
            ) from None

    @classmethod
    def open(cls, bus_name: str, address: int = FAULTBOARD_ADDR) -> FaultBoard:
        """``i2c-1`` or ``1`` -> /dev/i2c-1 through smbus2."""
        from smbus2 import SMBus

        number = bus_name.removeprefix("i2c-")
        if not number.isdigit():
            raise FaultBoardError(f"fault board bus {bus_name!r} is not i2c-N")
        try:
            bus = SMBus(int(number))
        except OSError as exc:
            raise FaultBoardError(f"cannot open /dev/i2c-{number}: {exc.strerror}") from None
        return cls(bus, address)

    def _set(self, port: int, bit: int, on: bool) -> None:
        value = self._olat[port] | (1 << bit) if on else self._olat[port] & ~(1 << bit)
        try:
            self.bus.write_byte_data(self.address, OLATA + port, value)
        except OSError as exc:
            raise FaultBoardError(f"fault board write failed: {exc.strerror or exc}") from None
        self._olat[port] = value

    def outputs(self) -> tuple[int, int]:
        """What the board's output latches hold, read back from the chip."""
        return (self.bus.read_byte_data(self.address, OLATA),
                self.bus.read_byte_data(self.address, OLATB))

    # -- the FaultInjector face ----------------------------------------------------------------
    def relay(self, channel: int | str, mode: str) -> dict[str, Any]:
        name = {0: "K1", 1: "K2"}.get(channel, str(channel).upper()) \
            if isinstance(channel, int) else channel.upper()
        bit = RELAY_BITS.get((name, mode))
        if bit is None:
            raise FaultBoardError(f"the fault board cannot make relay {channel!r} {mode!r}; "
                                  "channels K1/K2, modes stuck_open/stuck_closed/welded")
        self._set(0, bit, True)
        return {"kind": "relay", "channel": name, "mode": mode}

    def nfault(self, driver: int | str, cycles: int | None = None,
               ms: float | None = None) -> dict[str, Any]:
        if cycles is not None or ms is not None:
            raise FaultBoardError("timed nFAULT pulses need the emulator; the fault board holds "
                                  "the line until cleared")
        bit = DRIVER_BITS.get(str(driver).lower())
        if bit is None:
            raise FaultBoardError(f"unknown driver {driver!r}; use front or rear")
        self._set(0, bit, True)
        return {"kind": "nfault", "driver": driver, "duration_us": None}

    def current(self, amps: float) -> dict[str, Any]:
        """Any positive current switches the fixed load in (about 6 A at 7.4 V)."""
        self._set(1, LOAD_SWITCH, amps > 0)
        return {"kind": "current", "load_switch": amps > 0}

    def estop_press(self) -> None:
        """Open the E-stop loop: the DUT sees its button pressed."""
        self._set(1, ESTOP_LOOP_OPEN, True)

    def estop_release(self) -> None:
        """Close the E-stop loop again: the DUT sees its button released."""
        self._set(1, ESTOP_LOOP_OPEN, False)

    @property
    def estop_pressed(self) -> bool:
        return bool(self._olat[1] & (1 << ESTOP_LOOP_OPEN))

    def clear(self, kind: str, **args: Any) -> dict[str, Any]:
        if kind == "relay":
            for bit in set(RELAY_BITS.values()):
                self._set(0, bit, False)
        elif kind == "nfault":
            self._set(0, NFAULT_FRONT, False)
            self._set(0, NFAULT_REAR, False)
        elif kind == "current":
            self._set(1, LOAD_SWITCH, False)
        elif kind in ("brownout", "i2c_nack", "obstacle", "jam", "uart"):
            pass  # not on the fault board: nothing is injected, so nothing to clear
        else:
            raise FaultBoardError(f"unknown fault kind {kind!r}")
        return {"kind": kind, "cleared": True}

    def release_all(self) -> None:
        for port in (0, 1):
            self._olat[port] = 0
            self.bus.write_byte_data(self.address, OLATA + port, 0)

    def close(self) -> None:
        try:
            self.release_all()
        finally:
            self.bus.close()
