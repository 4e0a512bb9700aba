"""The real bench's fault and instrument board: what a bench can do to the DUT and see of it
from outside, over the bench host's I2C bus (smbus2).

Three chips (docs/bench-wiring.md has the wiring table a technician builds from):

* an MCP23017 at 0x20 whose outputs pull the DUT's nFAULT lines low, force its relay-mirror
  loops open or closed, switch load steps onto the motor supply, open the E-stop button loop
  and switch the DUT's own supply off (power cycles);
* an MCP23017 at 0x21 whose inputs sense the DUT from outside, independent of its firmware:
  motor supply present after K1 and after K2, each motor's driven direction at its terminals,
  the E-stop loop's continuity and the DUT's supply;
* an INA219 at 0x40 on a 10 mohm shunt in the DUT's supply: current and voltage;
* two ADS1115 ADCs at 0x48 and 0x49 measuring each motor's terminal voltage (OUT1 - OUT2)
  through a divider and an RC low-pass: the PWM average, so signed duty = that / supply.

It knows the wiring and smbus2's method names and errors, nothing of the DUT's firmware.
Every output change is computed as whole latch bytes and written so that an I2C error leaves
the outputs as they were (or, if even the roll-back fails, everything released).
"""

from __future__ import annotations

import errno
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from rig.errors import UserError

FAULTBOARD_ADDR = 0x20  # outputs
SENSE_ADDR = 0x21  # inputs
MONITOR_ADDR = 0x40  # INA219 on the DUT's supply
# MCP23017 registers (IOCON.BANK = 0)
IODIRA, IODIRB, IPOLA, IPOLB = 0x00, 0x01, 0x02, 0x03
GPPUA, GPPUB, GPIOA, GPIOB, OLATA, OLATB = 0x0C, 0x0D, 0x12, 0x13, 0x14, 0x15
# INA219 registers (16-bit, MSB first on the wire)
INA_CONFIG, INA_SHUNT, INA_BUS = 0x00, 0x01, 0x02
INA_CONFIG_VALUE = 0x399F  # 32 V range, +-320 mV PGA, 12-bit, continuous shunt and bus
MONITOR_SHUNT_OHMS = 0.010
# ADS1115 duty meters: 0x48 (ADDR to GND) reads FL on AIN0-AIN1 and FR on AIN2-AIN3, 0x49
# (ADDR to VDD) RL and RR; each terminal through 30 k / 10 k (x0.25) with 0.1 uF across the
# 10 k (tau 0.75 ms: settled within 4 ms of a duty change)
DUTY_ADC_ADDRS = (0x48, 0x49)
DUTY_ADC_MOTORS = ((0, 1), (2, 3))
DUTY_DIVIDER_RATIO = 10.0 / (30.0 + 10.0)
ADS_CONVERSION, ADS_CONFIG = 0x00, 0x01
ADS_OS = 0x8000
ADS_MUX_PAIRS = (0b000, 0b011)  # AIN0-AIN1, AIN2-AIN3
ADS_PGA_FS_V = 2.048  # PGA 010: the divided 7.4 V supply is 1.85 V (clips at 8.19 V terminal)
# single-shot, +-2.048 V, 860 SPS (1.16 ms a conversion), comparator off
ADS_CONFIG_BASE = (0b010 << 9) | (1 << 8) | (0b111 << 5) | 0b11
ADS_CONVERSION_S = 1 / 860
ADS_CONVERSION_DEADLINE_S = 0.05  # ~40 conversion times: the chip is not converting
# a terminal voltage below this (V) counts as 0 when the supply reads too low to divide by
DUTY_MIN_SUPPLY_V = 1.0

# -- outputs, chip 0x20 port A: each drives a small N-MOSFET or analog switch ----------------
NFAULT_FRONT = 0  # pulls DRV8833 #1 nFAULT low (fault active)
NFAULT_REAR = 1  # pulls DRV8833 #2 nFAULT low
K1_MIRROR_FORCE_OPEN = 2  # opens K1's NC mirror loop (reads "energised")
K1_MIRROR_FORCE_CLOSED = 3  # shorts K1's mirror loop (reads "released")
K2_MIRROR_FORCE_OPEN = 4
K2_MIRROR_FORCE_CLOSED = 5
# -- outputs, chip 0x20 port B -----------------------------------------------------------------
LOAD_SWITCH = 0  # load step "overcurrent": 1.2 ohm across the motor supply
# opens a relay contact in series with the DUT's E-stop button loop: exactly a press, seen by
# the hardware coil cut and the GPIO alike (the button itself stays wired and still works)
ESTOP_LOOP_OPEN = 1
LOAD_THERMAL_WARNING = 2  # load step "thermal_warning": 2.4 ohm
LOAD_THERMAL_CRITICAL = 3  # load step "thermal_critical": 1.8 ohm
DUT_SUPPLY_OFF = 4  # energises a normally-closed relay in the DUT's supply: power off

# -- inputs, chip 0x21 (pull-ups on, IPOL set: 1 = the opto conducts = "yes") ---------------------
# port A: per motor FL, FR, RL, RR two bits: terminal OUT1 driven above OUT2 (forward), below
MOTOR_NAMES = ("fl", "fr", "rl", "rr")
SENSE_MOTOR_FWD = (0, 2, 4, 6)
SENSE_MOTOR_REV = (1, 3, 5, 7)
# port B
SENSE_MOTOR_SUPPLY = 0  # DRV8833 VM present (after K1 and K2 main contacts)
SENSE_K1_OUTPUT = 1  # supply present between K1 and K2 (tells which contact is open)
SENSE_ESTOP_LOOP = 2  # the E-stop loop is continuous (button released, loop relay closed)
SENSE_DUT_SUPPLY = 3  # the DUT's 3.3 V rail is up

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
RELAY_CHANNEL_BITS = {
    "K1": (1 << K1_MIRROR_FORCE_OPEN) | (1 << K1_MIRROR_FORCE_CLOSED),
    "K2": (1 << K2_MIRROR_FORCE_OPEN) | (1 << K2_MIRROR_FORCE_CLOSED),
}
DRIVER_BITS = {"front": NFAULT_FRONT, "drv0": NFAULT_FRONT, "0": NFAULT_FRONT,
               "rear": NFAULT_REAR, "drv1": NFAULT_REAR, "1": NFAULT_REAR}

# The DUT's control loop samples nFAULT once per period and needs this many low samples in a
# row to call it a fault (firmware_ref/config.py); a bench times pulses on the wall clock.
CONTROL_PERIOD_MS = 10.0
NFAULT_DEBOUNCE_CYCLES = 3
# Longest pulse the board times itself (it blocks the caller); longer: set, then clear.
MAX_PULSE_MS = 2000.0
# Slack allowed for the bench host's and the DUT's scheduling when judging a pulse.
PULSE_JITTER_MS = 5.0
NOMINAL_SUPPLY_V = 7.4  # the bench power supply feeding the DUT's battery input


@dataclass(frozen=True)
class LoadStep:
    """A power resistor the board switches across the motor supply (after K2)."""

    name: str
    bit: int
    ohms: float
    purpose: str

    def nominal_a(self, supply_v: float = NOMINAL_SUPPLY_V) -> float:
        return supply_v / self.ohms


LOAD_STEPS = {
    step.name: step for step in (
        LoadStep("overcurrent", LOAD_SWITCH, 1.2, "over the 5 A over-current limit: trips at once"),
        LoadStep("thermal_warning", LOAD_THERMAL_WARNING, 2.4,
                 "steady estimate ~76 C: above the 70 C warning, below the 85 C critical"),
        LoadStep("thermal_critical", LOAD_THERMAL_CRITICAL, 1.8,
                 "steady estimate ~115 C: crosses 85 C critical after ~9 s"),
    )
}
LOAD_BITS_MASK = sum(1 << s.bit for s in LOAD_STEPS.values())


class FaultBoardError(UserError):
    """The fault board is missing, not answering, or asked for a fault it cannot make."""


class SMBusLike(Protocol):
    """The part of smbus2.SMBus this board uses (rig/sim has a transport with the same face)."""

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...

    def read_byte_data(self, i2c_addr: int, register: int) -> int: ...

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]: ...

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: list[int]) -> None: ...

    def close(self) -> None: ...


def _why(exc: OSError) -> str:
    """smbus2's errors as a technician reads them (errno name and the usual cause)."""
    hints = {
        errno.EREMOTEIO: "no ACK: chip missing, unpowered or at another address",
        errno.ENXIO: "no ACK: chip missing, unpowered or at another address",
        errno.ETIMEDOUT: "bus timeout: SDA/SCL held low (a hung chip or a short)",
        errno.EAGAIN: "arbitration lost: another master on the bus",
        errno.EBADF: "the I2C bus is closed",
        errno.EIO: "I/O error on the bus",
    }
    name = errno.errorcode.get(exc.errno, "?") if exc.errno is not None else "?"
    return f"{name}: {hints.get(exc.errno or 0, exc.strerror or str(exc))}"


def nfault_pulse_samples(ms: float, period_ms: float = CONTROL_PERIOD_MS) -> tuple[int, int]:
    """How many control-loop samples a pulse of ``ms`` can land on: (fewest, most)."""
    fewest = int(ms // period_ms)
    most = fewest + 1 if ms % period_ms else fewest
    return fewest, most


def nfault_pulse_verdict(ms: float, period_ms: float = CONTROL_PERIOD_MS,
                         debounce: int = NFAULT_DEBOUNCE_CYCLES,
                         jitter_ms: float = PULSE_JITTER_MS) -> str:
    """``ignored`` (never ``debounce`` samples), ``trips`` (always) or ``ambiguous`` for a
    pulse of ``ms`` give or take ``jitter_ms``, sampled every ``period_ms``."""
    most = nfault_pulse_samples(ms + jitter_ms, period_ms)[1]
    fewest = nfault_pulse_samples(max(0.0, ms - jitter_ms), period_ms)[0]
    if most < debounce:
        return "ignored"
    if fewest >= debounce:
        return "trips"
    return "ambiguous"


def _channel_name(channel: int | str) -> str:
    if isinstance(channel, int) and not isinstance(channel, bool):
        return {0: "K1", 1: "K2"}.get(channel, str(channel))
    return str(channel).upper()


class FaultBoard:
    """Drives the fault and instrument board; every output starts released (no fault).

    Thread-safe: the bench host serves several clients and times pulses itself.
    """

    def __init__(
        self,
        bus: SMBusLike,
        address: int = FAULTBOARD_ADDR,
        sense_address: int | None = SENSE_ADDR,
        monitor_address: int | None = MONITOR_ADDR,
        duty_addresses: tuple[int, int] | None = DUTY_ADC_ADDRS,
        sleep: Callable[[float], None] = time.sleep,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.bus = bus
        self.address = address
        self.sense_address = sense_address
        self.monitor_address = monitor_address
        self.duty_addresses = duty_addresses
        self._sleep = sleep
        self._monotonic = monotonic
        self._lock = threading.RLock()
        self._olat = [0, 0]
        try:
            # latches first, then directions: the pins never glitch to a fault
            self.bus.write_byte_data(address, OLATA, 0)
            self.bus.write_byte_data(address, OLATB, 0)
            self.bus.write_byte_data(address, IODIRA, 0)
            self.bus.write_byte_data(address, IODIRB, 0)
        except OSError as exc:
            raise FaultBoardError(
                f"no fault board at I2C 0x{address:02X} ({_why(exc)}); check the bench wiring "
                "(docs/bench-wiring.md) and the bench host's --i2c bus"
            ) from None
        try:
            if sense_address is not None:
                for reg, value in ((IODIRA, 0xFF), (IODIRB, 0xFF), (GPPUA, 0xFF),
                                   (GPPUB, 0xFF), (IPOLA, 0xFF), (IPOLB, 0xFF)):
                    self._checked_write(sense_address, reg, value, "sense inputs")
            if monitor_address is not None:
                self._write_word(monitor_address, INA_CONFIG, INA_CONFIG_VALUE, "current monitor")
            for adc in duty_addresses or ():
                # the base configuration without OS: answers, stays powered down
                self._write_word(adc, ADS_CONFIG, ADS_CONFIG_BASE, "duty ADC")
        except FaultBoardError:
            self._best_effort_release()
            raise

    @classmethod
    def open(cls, bus_name: str, address: int = FAULTBOARD_ADDR, **kwargs: Any) -> FaultBoard:
        """``i2c-1`` or ``1`` -> /dev/i2c-1 through smbus2."""
        from smbus2 import SMBus

        number = str(bus_name).removeprefix("i2c-")
        if not number.isdigit():
            raise FaultBoardError(f"fault board bus {bus_name!r} is not i2c-N")
        try:
            bus = SMBus(int(number))
        except OSError as exc:
            raise FaultBoardError(
                f"cannot open /dev/i2c-{number}: {exc.strerror or exc} (is the I2C interface "
                "enabled and the user in the i2c group?)"
            ) from None
        try:
            return cls(bus, address, **kwargs)
        except FaultBoardError:
            bus.close()
            raise

    # -- register access -----------------------------------------------------------------------
    def _checked_write(self, addr: int, reg: int, value: int, what: str) -> None:
        try:
            self.bus.write_byte_data(addr, reg, value)
        except OSError as exc:
            raise FaultBoardError(
                f"{what} at I2C 0x{addr:02X} did not take register 0x{reg:02X} ({_why(exc)})"
            ) from None

    def _read(self, addr: int, reg: int, what: str) -> int:
        try:
            return self.bus.read_byte_data(addr, reg)
        except OSError as exc:
            raise FaultBoardError(
                f"{what} at I2C 0x{addr:02X}: read of register 0x{reg:02X} failed ({_why(exc)})"
            ) from None

    def _write_word(self, addr: int, reg: int, value: int, what: str) -> None:
        try:
            self.bus.write_i2c_block_data(addr, reg, [value >> 8 & 0xFF, value & 0xFF])
        except OSError as exc:
            raise FaultBoardError(
                f"{what} at I2C 0x{addr:02X} did not take register 0x{reg:02X} ({_why(exc)})"
            ) from None

    def _read_word(self, addr: int, reg: int, what: str) -> int:
        try:
            hi, lo = self.bus.read_i2c_block_data(addr, reg, 2)
        except OSError as exc:
            raise FaultBoardError(
                f"{what} at I2C 0x{addr:02X}: read of register 0x{reg:02X} failed ({_why(exc)})"
            ) from None
        return (hi << 8) | lo

    def _apply(self, port_a: int, port_b: int) -> None:
        """Write both latches; on an error restore what was there, so nothing is half-set."""
        with self._lock:
            old = list(self._olat)
            new = [port_a & 0xFF, port_b & 0xFF]
            written: list[int] = []
            try:
                for port in (0, 1):
                    if new[port] != old[port]:
                        self.bus.write_byte_data(self.address, OLATA + port, new[port])
                        written.append(port)
            except OSError as exc:
                why = _why(exc)
                try:
                    for port in written:
                        self.bus.write_byte_data(self.address, OLATA + port, old[port])
                except OSError:
                    self._best_effort_release()
                    raise FaultBoardError(
                        f"fault board write failed ({why}) and so did the roll-back; every "
                        "output was released (check the bench's I2C wiring)"
                    ) from None
                raise FaultBoardError(
                    f"fault board write failed ({why}); outputs left as they were"
                ) from None
            self._olat = new

    def _update(self, port: int, set_bits: int = 0, clear_bits: int = 0) -> None:
        with self._lock:
            value = (self._olat[port] & ~clear_bits) | set_bits
            a, b = self._olat
            self._apply(value if port == 0 else a, value if port == 1 else b)

    def _best_effort_release(self) -> None:
        for port in (0, 1):
            try:
                self.bus.write_byte_data(self.address, OLATA + port, 0)
                self._olat[port] = 0
            except OSError:
                pass

    def outputs(self) -> tuple[int, int]:
        """What the board's output latches hold, read back from the chip."""
        with self._lock:
            return (self._read(self.address, OLATA, "fault board"),
                    self._read(self.address, OLATB, "fault board"))

    # -- faults ----------------------------------------------------------------------------------
    def relay(self, channel: int | str, mode: str) -> dict[str, Any]:
        name = _channel_name(channel)
        bit = RELAY_BITS.get((name, mode))
        if bit is None:
            raise FaultBoardError(f"the fault board cannot make relay {channel!r} {mode!r}; "
                                  "channels K1/K2, modes stuck_open/stuck_closed/welded")
        # the two switches of one channel are exclusive
        self._update(0, set_bits=1 << bit, clear_bits=RELAY_CHANNEL_BITS[name])
        return {"kind": "relay", "channel": name, "mode": mode}

    def nfault(self, driver: int | str, cycles: int | None = None,
               ms: float | None = None) -> dict[str, Any]:
        """Pull a DRV8833's nFAULT low: for ``ms`` of wall-clock time (the call returns when
        the pulse is over, with its measured length), or until cleared."""
        bit = DRIVER_BITS.get(str(driver).lower())
        if bit is None:
            raise FaultBoardError(f"unknown driver {driver!r}; use front or rear")
        if cycles is not None:
            raise FaultBoardError(
                "a bench times nFAULT pulses in ms, not control cycles: at a 10 ms period with "
                "a 3-cycle debounce, ms<=15 is ignored and ms>=35 trips (docs/bench-wiring.md)"
            )
        if ms is None:
            self._update(0, set_bits=1 << bit)
            return {"kind": "nfault", "driver": driver, "duration_us": None}
        if not 0 < ms <= MAX_PULSE_MS:
            raise FaultBoardError(
                f"nFAULT pulse of {ms} ms: give 0 < ms <= {MAX_PULSE_MS:g} (longer: set, then "
                "clear)"
            )
        with self._lock:
            self._update(0, set_bits=1 << bit)
            start = self._monotonic()
            try:
                self._sleep_until(start + ms / 1000)
            finally:
                self._end_pulse(0, 1 << bit)
            measured_ms = (self._monotonic() - start) * 1000
        fewest, most = nfault_pulse_samples(measured_ms)
        return {"kind": "nfault", "driver": driver, "duration_us": round(measured_ms * 1000),
                "requested_ms": ms, "samples": [fewest, most],
                "verdict": nfault_pulse_verdict(ms)}

    def _end_pulse(self, port: int, bits: int) -> None:
        """End a timed output; if that write fails, release everything rather than leave
        the DUT with a fault held (or unpowered) that nobody asked for."""
        try:
            self._update(port, clear_bits=bits)
        except FaultBoardError as exc:
            self._best_effort_release()
            raise FaultBoardError(f"{exc}; every output released instead") from None

    def _sleep_until(self, deadline: float) -> None:
        while (left := deadline - self._monotonic()) > 0:
            self._sleep(min(left, 0.05))

    def load(self, step: str | None) -> dict[str, Any]:
        """Switch one load step onto the motor supply (``None``/"off": none)."""
        if step in (None, "off", "none"):
            self._update(1, clear_bits=LOAD_BITS_MASK)
            return {"kind": "current", "load": None}
        chosen = LOAD_STEPS.get(str(step))
        if chosen is None:
            raise FaultBoardError(
                f"no load step {step!r}; the board has {', '.join(LOAD_STEPS)} (or off)"
            )
        self._update(1, set_bits=1 << chosen.bit, clear_bits=LOAD_BITS_MASK)
        return {"kind": "current", "load": chosen.name, "ohms": chosen.ohms,
                "nominal_a": round(chosen.nominal_a(), 3)}

    def current(self, amps: float) -> dict[str, Any]:
        """The load step whose nominal current is nearest ``amps`` (within 30 %); 0: off."""
        if amps <= 0:
            return self.load(None)
        best = min(LOAD_STEPS.values(), key=lambda s: abs(s.nominal_a() - amps))
        if abs(best.nominal_a() - amps) > 0.3 * amps:
            steps = ", ".join(f"{s.name} ~{s.nominal_a():.1f} A" for s in LOAD_STEPS.values())
            raise FaultBoardError(f"no load step near {amps:g} A; the board has {steps}")
        return self.load(best.name)

    @property
    def load_step(self) -> str | None:
        for step in LOAD_STEPS.values():
            if self._olat[1] >> step.bit & 1:
                return step.name
        return None

    def estop_press(self) -> None:
        """Open the E-stop loop: the DUT sees its button pressed."""
        self._update(1, set_bits=1 << ESTOP_LOOP_OPEN)

    def estop_release(self) -> None:
        """Close the E-stop loop again: the DUT sees its button released."""
        self._update(1, clear_bits=1 << ESTOP_LOOP_OPEN)

    @property
    def estop_pressed(self) -> bool:
        return bool(self._olat[1] & (1 << ESTOP_LOOP_OPEN))

    # -- the DUT's supply ------------------------------------------------------------------------
    def power_off(self) -> None:
        self._update(1, set_bits=1 << DUT_SUPPLY_OFF)

    def power_on(self) -> None:
        self._update(1, clear_bits=1 << DUT_SUPPLY_OFF)

    @property
    def powered(self) -> bool:
        return not self._olat[1] & (1 << DUT_SUPPLY_OFF)

    def power_cycle(self, off_ms: float = 500.0) -> dict[str, Any]:
        """Supply off for ``off_ms`` (wall clock), then on; the DUT boots from flash."""
        if not 0 < off_ms <= 10_000:
            raise FaultBoardError(f"off time {off_ms} ms: give 0 < off_ms <= 10000")
        with self._lock:
            self.power_off()
            try:
                self._sleep_until(self._monotonic() + off_ms / 1000)
            finally:
                self._end_pulse(1, 1 << DUT_SUPPLY_OFF)
        return {"off_ms": off_ms}

    # -- clearing --------------------------------------------------------------------------------
    def clear(self, kind: str, **args: Any) -> dict[str, Any]:
        if kind == "relay":
            if args.get("channel") is not None:
                name = _channel_name(args["channel"])
                if name not in RELAY_CHANNEL_BITS:
                    raise FaultBoardError(f"unknown relay channel {args['channel']!r}; K1 or K2")
                self._update(0, clear_bits=RELAY_CHANNEL_BITS[name])
            else:
                self._update(0, clear_bits=RELAY_CHANNEL_BITS["K1"] | RELAY_CHANNEL_BITS["K2"])
        elif kind == "nfault":
            if args.get("driver") is not None:
                bit = DRIVER_BITS.get(str(args["driver"]).lower())
                if bit is None:
                    raise FaultBoardError(f"unknown driver {args['driver']!r}; use front or rear")
                self._update(0, clear_bits=1 << bit)
            else:
                self._update(0, clear_bits=(1 << NFAULT_FRONT) | (1 << NFAULT_REAR))
        elif kind == "current":
            self._update(1, clear_bits=LOAD_BITS_MASK)
        elif kind == "estop":
            self.estop_release()
        elif kind in ("brownout", "i2c_nack", "obstacle", "jam", "uart"):
            pass  # not on the fault board: nothing is injected, so nothing to clear
        else:
            raise FaultBoardError(f"unknown fault kind {kind!r}")
        return {"kind": kind, "cleared": True}

    def release_all(self) -> None:
        """Every output released: no fault, loop closed, no load, DUT powered."""
        self._apply(0, 0)

    # -- instruments -----------------------------------------------------------------------------
    def senses(self) -> dict[str, Any]:
        """What the sense inputs see of the DUT right now (independent of its firmware)."""
        if self.sense_address is None:
            raise FaultBoardError("this bench has no sense inputs (MCP23017 at 0x21)")
        with self._lock:
            a = self._read(self.sense_address, GPIOA, "sense inputs")
            b = self._read(self.sense_address, GPIOB, "sense inputs")
        motors: dict[str, str] = {}
        for name, fwd, rev in zip(MOTOR_NAMES, SENSE_MOTOR_FWD, SENSE_MOTOR_REV, strict=True):
            f, r = a >> fwd & 1, a >> rev & 1
            motors[name] = "invalid" if f and r else "forward" if f else "reverse" if r else \
                "stopped"
        return {
            "motor_supply": bool(b >> SENSE_MOTOR_SUPPLY & 1),
            "k1_output": bool(b >> SENSE_K1_OUTPUT & 1),
            "estop_loop_closed": bool(b >> SENSE_ESTOP_LOOP & 1),
            "dut_supply": bool(b >> SENSE_DUT_SUPPLY & 1),
            "motors": motors,
            "raw": [a, b],
        }

    def supply(self) -> dict[str, Any]:
        """The current monitor: current into the DUT (A) and its supply voltage (V)."""
        if self.monitor_address is None:
            raise FaultBoardError("this bench has no current monitor (INA219 at 0x40)")
        with self._lock:
            shunt = self._read_word(self.monitor_address, INA_SHUNT, "current monitor")
            bus = self._read_word(self.monitor_address, INA_BUS, "current monitor")
        signed = shunt - 0x10000 if shunt & 0x8000 else shunt
        return {
            "current_a": round(signed * 10e-6 / MONITOR_SHUNT_OHMS, 4),
            "bus_v": round((bus >> 3) * 4e-3, 3),
            "overflow": bool(bus & 1),
        }

    def _terminal_v(self, adc: int, mux: int) -> float:
        """One single-shot conversion of a motor's OUT1 - OUT2, in volts at the terminals."""
        self._write_word(adc, ADS_CONFIG, ADS_OS | mux << 12 | ADS_CONFIG_BASE, "duty ADC")
        deadline = self._monotonic() + ADS_CONVERSION_DEADLINE_S
        # no poll can succeed before one conversion time: wait that out first (less bus
        # traffic, and one poll usually does)
        self._sleep(ADS_CONVERSION_S)
        while not self._read_word(adc, ADS_CONFIG, "duty ADC") & ADS_OS:
            if self._monotonic() > deadline:
                raise FaultBoardError(
                    f"duty ADC at I2C 0x{adc:02X} did not finish a conversion in "
                    f"{ADS_CONVERSION_DEADLINE_S * 1000:g} ms (a hung chip?)"
                )
            self._sleep(0.0005)
        code = self._read_word(adc, ADS_CONVERSION, "duty ADC")
        signed = code - 0x10000 if code & 0x8000 else code
        return signed * ADS_PGA_FS_V / 32768 / DUTY_DIVIDER_RATIO

    @staticmethod
    def duty_resolution(supply_v: float) -> float:
        """The duty meter's worst-case resolution at ``supply_v``: one ADC LSB at the
        terminals plus one INA219 bus LSB (at full duty), relative to the supply."""
        terminal_lsb = ADS_PGA_FS_V / 32768 / DUTY_DIVIDER_RATIO
        return (terminal_lsb + 4e-3) / max(supply_v, DUTY_MIN_SUPPLY_V)

    def duty(self) -> dict[str, Any]:
        """Each motor's signed duty from outside: its terminals' PWM average over the motor
        supply (the INA219's bus voltage); + is forward (OUT1 above OUT2)."""
        if self.duty_addresses is None:
            raise FaultBoardError("this bench has no duty ADCs (ADS1115 at 0x48/0x49)")
        if self.monitor_address is None:
            raise FaultBoardError("the duty meter divides by the supply voltage: this bench "
                                  "has no current monitor (INA219 at 0x40)")
        with self._lock:
            volts: dict[str, float] = {}
            for adc, motors in zip(self.duty_addresses, DUTY_ADC_MOTORS, strict=True):
                for motor, mux in zip(motors, ADS_MUX_PAIRS, strict=True):
                    volts[MOTOR_NAMES[motor]] = self._terminal_v(adc, mux)
            supply_v = self.supply()["bus_v"]
        resolution = self.duty_resolution(supply_v)
        if supply_v < DUTY_MIN_SUPPLY_V:
            live = {m: v for m, v in volts.items() if abs(v) > 0.05}
            if live:
                raise FaultBoardError(
                    f"motor terminals read {live} V but the supply reads {supply_v} V: check "
                    "the duty meter's dividers and the monitor's VBUS wire"
                )
            duties = dict.fromkeys(volts, 0.0)
        else:
            duties = {m: round(v / supply_v, 5) for m, v in volts.items()}
        return {"duty": duties, "terminal_v": {m: round(v, 4) for m, v in volts.items()},
                "supply_v": supply_v, "resolution": round(resolution, 6)}

    def state(self) -> dict[str, Any]:
        """The outputs as names (what this board is doing to the DUT)."""
        a, b = self._olat
        relays = {}
        for name in ("K1", "K2"):
            mode = "none"
            for (ch, m), bit in RELAY_BITS.items():
                if ch == name and a >> bit & 1:
                    mode = "stuck_open" if m == "stuck_open" else "welded"
            relays[name] = mode
        return {
            "nfault": {"front": bool(a >> NFAULT_FRONT & 1), "rear": bool(a >> NFAULT_REAR & 1)},
            "relay": relays,
            "load": self.load_step,
            "estop_loop_open": self.estop_pressed,
            "dut_powered": self.powered,
            "latches": [a, b],
        }

    def close(self) -> None:
        try:
            self.release_all()
        finally:
            self.bus.close()
