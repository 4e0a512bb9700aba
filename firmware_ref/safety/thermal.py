"""SAFE-THERMAL: a first-order thermal estimate of the DRV8833 pair from INA219 current, plus
the instantaneous over-current and brown-out checks on the same reading.

Pure numbers per control cycle; it knows nothing of I2C, of the INA219 registers or of states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from firmware_ref.config import FirmwareConfig
from firmware_ref.hal import US_PER_S


class ThermalModel:
    """dT/dt = (T_ambient + G * I^2 - T) / tau, integrated exactly for a current held over dt.

    ``G`` (C/A^2) is the steady-state rise per squared supply ampere. The INA219 sees the sum
    of the four bridge currents; split evenly, each DRV8833 dissipates 2 * (I/4)^2 * R_ds(on).
    With R_ds(on) (high + low side) 0.5 ohm hot and R_theta_JA 90 C/W for the package on a
    small two-layer board: G = 0.5 * 90 / 8 = 5.6 C/A^2. Calibrate both on a real board.
    """

    def __init__(self, ambient_c: float, gain_c_per_a2: float, tau_s: float) -> None:
        self.ambient_c = ambient_c
        self.gain_c_per_a2 = gain_c_per_a2
        self.tau_s = tau_s
        self.temperature_c = ambient_c

    def steady_state_c(self, current_a: float) -> float:
        return self.ambient_c + self.gain_c_per_a2 * current_a * current_a

    def update(self, current_a: float, dt_us: int) -> float:
        if dt_us > 0:
            alpha = 1.0 - math.exp(-(dt_us / US_PER_S) / self.tau_s)
            self.temperature_c += (self.steady_state_c(current_a) - self.temperature_c) * alpha
        return self.temperature_c


class PowerEvent(Enum):
    THERMAL_CRITICAL = "thermal_critical"
    OVERCURRENT = "overcurrent"
    BROWNOUT = "brownout"
    MONITOR_FAILED = "monitor_failed"


@dataclass(frozen=True)
class PowerReading:
    bus_voltage_v: float
    current_a: float


class PowerMonitor:
    """Per-cycle judgement of the INA219 reading; each event is reported once per episode."""

    def __init__(self, config: FirmwareConfig) -> None:
        self.config = config
        self.thermal = ThermalModel(
            config.thermal_ambient_c, config.thermal_gain_c_per_a2, config.thermal_tau_s
        )
        self.warning = False
        self.critical = False  # above critical, not yet back below its clear threshold
        self.overcurrent = False
        self.brownout = False
        self.failed_cycles = 0
        self.monitor_failed = False
        self.latest: PowerReading | None = None
        self._last_current_a = 0.0
        self._last_update_us: int | None = None
        self.peak_temperature_c = self.thermal.temperature_c

    @property
    def temperature_c(self) -> float:
        return self.thermal.temperature_c

    def update(self, now_us: int, reading: PowerReading | None) -> list[PowerEvent]:
        """Take one cycle's reading (None = INA219 read failed) and return new events."""
        cfg = self.config
        events: list[PowerEvent] = []
        dt = 0 if self._last_update_us is None else now_us - self._last_update_us
        self._last_update_us = now_us
        self.latest = reading
        if reading is None or not (
            math.isfinite(reading.current_a) and math.isfinite(reading.bus_voltage_v)
        ):
            # hold the last current for the estimate; losing the monitor for long is a fault
            self.failed_cycles += 1
            self.thermal.update(self._last_current_a, dt)
            if self.failed_cycles >= cfg.power_monitor_fail_cycles and not self.monitor_failed:
                self.monitor_failed = True
                events.append(PowerEvent.MONITOR_FAILED)
        else:
            self.failed_cycles = 0
            self.monitor_failed = False
            current = abs(reading.current_a)
            self._last_current_a = current
            self.thermal.update(current, dt)
            if current > cfg.overcurrent_limit_a:
                if not self.overcurrent:
                    self.overcurrent = True
                    events.append(PowerEvent.OVERCURRENT)
            else:
                self.overcurrent = False
            if reading.bus_voltage_v < cfg.brownout_v:
                if not self.brownout:
                    self.brownout = True
                    events.append(PowerEvent.BROWNOUT)
            elif reading.bus_voltage_v >= cfg.brownout_clear_v:
                self.brownout = False
        t = self.thermal.temperature_c
        self.peak_temperature_c = max(self.peak_temperature_c, t)
        if t >= cfg.thermal_warning_c:
            self.warning = True
        elif t < cfg.thermal_warning_clear_c:
            self.warning = False
        if t >= cfg.thermal_critical_c:
            if not self.critical:
                self.critical = True
                events.append(PowerEvent.THERMAL_CRITICAL)
        elif t < cfg.thermal_critical_clear_c:
            self.critical = False
        return events

    def blockers(self) -> list[str]:
        """Conditions that must clear before a reset may proceed."""
        cfg = self.config
        out: list[str] = []
        if self.critical:
            out.append(
                f"driver temperature estimate {self.temperature_c:.1f} C has not fallen below "
                f"{cfg.thermal_critical_clear_c:g} C"
            )
        if self.latest is None:
            out.append("INA219 power monitor not readable")
            return out
        if self.overcurrent:
            out.append(f"supply current above {cfg.overcurrent_limit_a:g} A")
        if self.brownout:
            out.append(f"supply voltage below {cfg.brownout_clear_v:g} V")
        return out
