"""The firmware application: boot, the fixed-period control loop, and the channel-facing API.

Wires the drivers on a BoardIO to the SafetyCore and runs them on the scheduler; it knows
nothing of the bench, the emulator or any transport (channels call it with a ``source`` tag).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from firmware_ref.board import BoardIO
from firmware_ref.config import DEFAULT_CONFIG, FirmwareConfig
from firmware_ref.drivers.bno055 import Bno055
from firmware_ref.drivers.drv8833 import Decay, Drv8833Motors
from firmware_ref.drivers.encoders import WheelEncoders
from firmware_ref.drivers.ina219 import Ina219
from firmware_ref.drivers.mcp23017 import Mcp23017
from firmware_ref.drivers.ultrasonic import MIN_CYCLE_US, Ultrasonic
from firmware_ref.hal import DigitalOut
from firmware_ref.motion.drive import WheelDuties
from firmware_ref.motion.mecanum import DEFAULT_GEOMETRY, MecanumGeometry, WheelSpeeds
from firmware_ref.safety.core import CycleReadings, SafetyCore, SafetyStatus
from firmware_ref.safety.relay_monitor import Pair
from firmware_ref.safety.state import CmdVelResult, RequestResult, Transition
from firmware_ref.safety.thermal import PowerReading
from firmware_ref.scheduler import Scheduler, Timer
from firmware_ref.settings import SettingsStore
from firmware_ref.wifi.manager import WifiManager, WifiStatus

FIRMWARE_VERSION = "0.1.0"
IMU_PERIOD_US = 100_000  # 10 Hz heading for telemetry; the IMU is not a safety input


class BoardOutputs:
    """The SafetyCore's output sink on real pins: the DRV8833 pair and the relay coils."""

    def __init__(self, motors: Drv8833Motors, coils: tuple[DigitalOut, DigitalOut]) -> None:
        self.motors = motors
        self.coils = coils

    def motor_stop_all(self) -> None:
        self.motors.stop_all()

    def set_wheel_duties(self, duties: WheelDuties) -> None:
        # slow decay: speed roughly linear in duty, and the off time brakes instead of coasting
        for index, duty in enumerate(duties):
            self.motors.set_motor(index, duty, Decay.SLOW)

    def set_relay_coils(self, k1: bool, k2: bool) -> None:
        self.coils[0].write(k1)
        self.coils[1].write(k2)


@dataclass(frozen=True)
class FirmwareStatus:
    """Everything telemetry and the console show: the safety snapshot plus the sensors."""

    safety: SafetyStatus
    uptime_us: int
    wheel_speeds_radps: WheelSpeeds
    range_m: float | None
    heading_deg: float | None
    imu_ready: bool
    i2c_errors: int
    control_period_us: int
    version: str = FIRMWARE_VERSION
    wifi: WifiStatus | None = None  # None: no Wi-Fi task attached (bench-only builds, tests)


class Firmware:
    """The robot's application, one instance per power cycle.

    Seed names: ``cmd_vel_callback``, ``safety_reset``, ``safety_confirm_reset``,
    ``safety_set_speed_limit``/``safety_get_speed_limit``, ``safety_feed_watchdog`` (fed by
    :meth:`control_tick`), ``motor_mecanum_drive`` and ``motor_stop_all`` (inside the core).
    """

    def __init__(
        self,
        io: BoardIO,
        scheduler: Scheduler,
        settings_store: SettingsStore,
        config: FirmwareConfig = DEFAULT_CONFIG,
        geometry: MecanumGeometry = DEFAULT_GEOMETRY,
    ) -> None:
        self.io = io
        self.scheduler = scheduler
        self.clock = scheduler.clock
        self.config = config
        self.settings_store = settings_store
        self.mcp = Mcp23017(io.i2c)
        self.ina = Ina219(io.i2c)
        self.motors = Drv8833Motors(io.motors, io.driver_nsleep)
        self.encoders = WheelEncoders(io.encoders)
        self.ultrasonic = Ultrasonic(io.ultrasonic)
        self.imu = Bno055(io.i2c, io.clock)
        self.outputs = BoardOutputs(self.motors, io.relay_coils)
        self.core = SafetyCore(scheduler, self.outputs, settings_store, config, geometry)
        self.boot_us: int | None = None
        self.control_timer: Timer | None = None
        self._timers: list[Timer] = []
        self.i2c_errors = 0
        self.ina_ready = False
        self.wheel_speeds = WheelSpeeds(0.0, 0.0, 0.0, 0.0)
        self.heading_deg: float | None = None
        self._last_tick_us: int | None = None
        self._ticks_since_range = 0
        self._ticks_since_imu = 0
        self._on_tick: list[Callable[[], None]] = []
        self.wifi: WifiManager | None = None
        self._imu_steps: Iterator[int] = iter(())

    # boot ---------------------------------------------------------------------------------
    def boot(self) -> None:
        """Load settings, bring up the drivers, install the E-stop ISR, self-test, start."""
        if self.boot_us is not None:
            raise RuntimeError("Firmware.boot() called twice; build a new Firmware per power cycle")
        self.boot_us = self.clock.now_us()
        self.motors.stop_all()
        self.motors.sleep(False)  # awake, so nFAULT reports (a sleeping chip never asserts it)
        self._init_i2c_chips()
        button = self.io.estop_button
        button.set_edge_callback(self._estop_isr)
        self.core.boot(self._pressed(button.read()))
        self.control_timer = self.scheduler.call_every(
            self.config.control_period_us, self.control_tick, "control_loop"
        )
        self._timers.append(self.control_timer)
        self._imu_steps = self.imu.init_steps()
        self._imu_step()

    def _imu_step(self) -> None:
        # driven here rather than by Bno055.start so shutdown() can cancel it
        try:
            delay = next(self._imu_steps)
        except (StopIteration, OSError):
            return  # ready, or failed (the IMU is not a safety input: status shows it)
        self._timers.append(self.scheduler.call_later(delay, self._imu_step, "bno055_init"))

    def _init_i2c_chips(self) -> None:
        # a chip that fails here is retried by the loop; until then its reads count as failed
        try:
            self.mcp.init()
        except OSError:
            self.i2c_errors += 1
        self.ina_ready = self._try_init_ina()

    def _try_init_ina(self) -> bool:
        try:
            self.ina.init()
        except OSError:
            self.i2c_errors += 1
            return False
        return True

    def attach_wifi(self, wifi: WifiManager) -> None:
        """Run ``wifi`` as this power cycle's Wi-Fi task (stopped by :meth:`shutdown`)."""
        if self.wifi is not None:
            raise RuntimeError("a Wi-Fi task is already attached to this power cycle")
        self.wifi = wifi

    def shutdown(self) -> None:
        """Power off: stop timers and the ISR (the emulator tears a board down this way)."""
        if self.wifi is not None:
            self.wifi.shutdown()
        for timer in self._timers:
            timer.cancel()
        self.core.power_off()
        self.io.estop_button.set_edge_callback(None)
        self.outputs.motor_stop_all()
        self.outputs.set_relay_coils(False, False)

    def _pressed(self, level: bool) -> bool:
        return level == self.config.estop_pressed_level

    def _estop_isr(self, level: bool) -> None:
        self.core.button_edge(self._pressed(level))

    # the control loop ---------------------------------------------------------------------
    def control_tick(self) -> None:
        """One CONTROL_PERIOD_US cycle: read MCP23017 + INA219, then the core decides."""
        now = self.clock.now_us()
        nfault, mirrors = self._read_mcp()
        power = self._read_ina()
        self.core.control_tick(CycleReadings(nfault=nfault, relay_mirrors=mirrors, power=power))
        self._read_motion_sensors(now)
        for hook in self._on_tick:
            hook()

    def _read_mcp(self) -> tuple[Pair | None, Pair | None]:
        try:
            inputs = self.mcp.read_inputs()
        except OSError:
            # Mcp23017ConfigLost re-initialises the chip itself; the cycle still counts failed
            self.i2c_errors += 1
            return None, None
        return (inputs.nfault_drv0, inputs.nfault_drv1), (inputs.relay_fb_k1, inputs.relay_fb_k2)

    def _read_ina(self) -> PowerReading | None:
        try:
            if not self.ina_ready or not self.ina.calibration_intact():
                # reset by a brown-out: current would read 0 A, which must not look healthy
                self.ina_ready = self._try_init_ina()
                return None
            reading = self.ina.read()
        except OSError:
            self.i2c_errors += 1
            return None
        if reading.overflow:
            # shunt beyond the PGA range: the true current is at least full scale
            return PowerReading(reading.bus_voltage_v, math.inf)
        return PowerReading(reading.bus_voltage_v, reading.current_a)

    def _read_motion_sensors(self, now: int) -> None:
        interval = 0 if self._last_tick_us is None else now - self._last_tick_us
        self._last_tick_us = now
        if interval > 0:
            self.wheel_speeds = self.encoders.update(interval)
        self._ticks_since_range += 1
        if self._ticks_since_range * self.config.control_period_us >= MIN_CYCLE_US:
            self._ticks_since_range = 0
            self.ultrasonic.trigger()
        self._ticks_since_imu += 1
        if (
            self.imu.ready
            and self._ticks_since_imu * self.config.control_period_us >= IMU_PERIOD_US
        ):
            self._ticks_since_imu = 0
            try:
                self.heading_deg = self.imu.read_euler().heading_deg
            except OSError:
                self.i2c_errors += 1

    def add_tick_hook(self, hook: Callable[[], None]) -> None:
        """Run ``hook`` after every control cycle (telemetry publishers attach here)."""
        self._on_tick.append(hook)

    # the channel-facing API ---------------------------------------------------------------
    def cmd_vel_callback(self, source: str, vx: float, vy: float, wz: float) -> CmdVelResult:
        """A /cmd_vel from any channel: clamped, applied now if SAFETY_NORMAL, else refused."""
        return self.core.cmd_vel_callback(source, vx, vy, wz)

    def safety_reset(self, source: str = "operator") -> RequestResult:
        return self.core.safety_reset(source)

    def safety_confirm_reset(self, source: str = "operator") -> RequestResult:
        return self.core.safety_confirm_reset(source)

    def safety_set_speed_limit(self, speed_limit_mps: float, source: str = "operator") -> float:
        """Raises SpeedLimitError (SpeedLimitAboveCapError above 1.2 m/s); limit unchanged."""
        return self.core.safety_set_speed_limit(speed_limit_mps, source)

    def safety_get_speed_limit(self) -> float:
        return self.core.safety_get_speed_limit()

    def soft_stop(self, source: str = "operator") -> RequestResult:
        return self.core.soft_stop(source)

    def service_clear_relay_fault(self, source: str = "service") -> RequestResult:
        """The technician's service procedure (see docs/safety.md, SAFE-RELAY)."""
        return self.core.service_clear_relay_fault(source)

    def add_transition_listener(self, listener: Callable[[Transition], None]) -> None:
        self.core.add_listener(listener)

    @property
    def estop_active(self) -> bool:
        """/emergency_stop_state: True whenever motors are inhibited."""
        return self.core.estop_active

    def status(self) -> FirmwareStatus:
        now = self.clock.now_us()
        return FirmwareStatus(
            safety=self.core.status(),
            uptime_us=0 if self.boot_us is None else now - self.boot_us,
            wheel_speeds_radps=self.wheel_speeds,
            range_m=self.ultrasonic.ultrasonic_get_last(),
            heading_deg=self.heading_deg,
            imu_ready=self.imu.ready,
            i2c_errors=self.i2c_errors,
            control_period_us=self.config.control_period_us,
            wifi=None if self.wifi is None else self.wifi.status(),
        )
