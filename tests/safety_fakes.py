"""A tiny plant for the pure SafetyCore: relay contacts with operate/release delay, a bouncing
E-stop button, nFAULT lines and an INA219 reading, all on one stepped clock.

Test-only; it mirrors the physical behaviour docs/hardware.md describes closely enough to
exercise every SAFE-* rule without the register-level simulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from firmware_ref.config import FirmwareConfig
from firmware_ref.hal import SteppedClock, ms
from firmware_ref.motion.drive import ZERO_DUTIES, WheelDuties
from firmware_ref.safety import CycleReadings, PowerReading, SafetyCore
from firmware_ref.scheduler import Scheduler, Timer, advance_to
from firmware_ref.settings import MemorySettingsStore, PersistedSettings

RELAY_OPERATE_US = 5_000
RELAY_RELEASE_US = 3_000


@dataclass
class RecordingOutputs:
    clock: SteppedClock
    duties: WheelDuties = ZERO_DUTIES
    coils: tuple[bool, bool] = (False, False)
    coil_changed_us: list[int] = field(default_factory=lambda: [0, 0])
    stop_calls: int = 0
    drive_calls: int = 0

    def motor_stop_all(self) -> None:
        self.stop_calls += 1
        self.duties = ZERO_DUTIES

    def set_wheel_duties(self, duties: WheelDuties) -> None:
        self.drive_calls += 1
        self.duties = duties

    def set_relay_coils(self, k1: bool, k2: bool) -> None:
        now = self.clock.now_us()
        for i, level in enumerate((k1, k2)):
            if level != self.coils[i]:
                self.coil_changed_us[i] = now
        self.coils = (k1, k2)

    @property
    def moving(self) -> bool:
        return any(d != 0.0 for d in self.duties)


@dataclass
class Plant:
    """The physical side: what the relay contacts, nFAULT lines and INA219 would show."""

    clock: SteppedClock
    outputs: RecordingOutputs
    button_pressed: bool = False
    button_changed_us: int = 0
    # per channel: None (healthy), "stuck_open", "stuck_closed"
    relay_fault: list[str | None] = field(default_factory=lambda: [None, None])
    nfault: list[bool] = field(default_factory=lambda: [False, False])
    mcp_fails: bool = False
    ina_fails: bool = False
    current_a: float = 0.5
    bus_voltage_v: float = 7.4
    relay_operate_us: int = RELAY_OPERATE_US
    relay_release_us: int = RELAY_RELEASE_US

    def _coil_energised(self, i: int) -> tuple[bool, int]:
        energised = self.outputs.coils[i] and not self.button_pressed
        changed = max(self.outputs.coil_changed_us[i], self.button_changed_us)
        return energised, changed

    def contact_closed(self, i: int) -> bool:
        if self.relay_fault[i] == "stuck_open":
            return False
        if self.relay_fault[i] == "stuck_closed":
            return True
        energised, changed = self._coil_energised(i)
        delay = self.relay_operate_us if energised else self.relay_release_us
        if self.clock.now_us() - changed >= delay:
            return energised
        return not energised

    def readings(self) -> CycleReadings:
        mcp = not self.mcp_fails
        return CycleReadings(
            nfault=(self.nfault[0], self.nfault[1]) if mcp else None,
            relay_mirrors=(self.contact_closed(0), self.contact_closed(1)) if mcp else None,
            power=None if self.ina_fails else PowerReading(self.bus_voltage_v, self.current_a),
        )


class Rig:
    """SafetyCore + plant + a control loop on a stepped clock."""

    def __init__(
        self,
        config: FirmwareConfig | None = None,
        settings: PersistedSettings | None = None,
        store: MemorySettingsStore | None = None,
        boot: bool = True,
        button_pressed: bool = False,
    ) -> None:
        self.config = config or FirmwareConfig()
        self.clock = SteppedClock()
        self.scheduler = Scheduler(self.clock)
        self.store = store or MemorySettingsStore(settings)
        self.outputs = RecordingOutputs(self.clock)
        self.plant = Plant(self.clock, self.outputs, button_pressed=button_pressed)
        self.core = SafetyCore(self.scheduler, self.outputs, self.store, self.config)
        self.ticks_at: list[int] = []
        self.control_timer: Timer | None = None
        if boot:
            self.boot()

    def boot(self) -> None:
        self.core.boot(self.plant.button_pressed)
        self.control_timer = self.scheduler.call_every(
            self.config.control_period_us, self._tick, "control"
        )

    def _tick(self) -> None:
        self.ticks_at.append(self.clock.now_us())
        self.core.control_tick(self.plant.readings())

    @property
    def now_us(self) -> int:
        return self.clock.now_us()

    def run_until(self, t_us: int) -> None:
        advance_to(self.clock, self.scheduler, t_us)

    def run_for(self, delta_us: int) -> None:
        self.run_until(self.now_us + delta_us)

    def run_ms(self, delta_ms: float) -> None:
        self.run_for(ms(delta_ms))

    def edge(self, pressed: bool) -> None:
        """One physical edge of the button contact (the ISR fires)."""
        self.plant.button_pressed = pressed
        self.plant.button_changed_us = self.now_us
        self.core.button_edge(pressed)

    def press(self, bounces: int = 3, bounce_gap_us: int = 1_000) -> None:
        """Press with contact bounce: pressed, released, pressed ... ending pressed."""
        for i in range(2 * bounces + 1):
            if i:
                self.run_for(bounce_gap_us)
            self.edge(i % 2 == 0)

    def release(self, bounces: int = 3, bounce_gap_us: int = 1_000) -> None:
        for i in range(2 * bounces + 1):
            if i:
                self.run_for(bounce_gap_us)
            self.edge(i % 2 == 1)

    def stall(self, delta_us: int) -> None:
        assert self.control_timer is not None
        self.scheduler.postpone(self.control_timer, self.now_us + delta_us)
