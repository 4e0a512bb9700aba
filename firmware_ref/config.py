"""Build-time firmware options (the sdkconfig's CONFIG_ROBOT_* values) as one typed, checked record.

Holds numbers only: what the options mean is documented where they are used (docs/safety.md);
this module knows nothing of the bench, the drivers or any channel implementation.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from firmware_ref.hal import US_PER_MS, US_PER_S

OptionValue = bool | int | str


class ConfigError(ValueError):
    """A firmware option is missing its meaning (unknown key) or holds a value out of range."""


# 10 ms: fast enough that the 500 ms cmd_vel timeout and the 3-cycle nFAULT debounce (30 ms)
# resolve well inside their specs, slow enough for one INA219 + one MCP23017 read per cycle at
# 400 kHz I2C with room to spare.
CONTROL_PERIOD_US = 10_000


@dataclass(frozen=True)
class FirmwareConfig:
    """Every tunable the firmware port reads; defaults are the robot's shipped sdkconfig."""

    # control loop and safety timings (integer microseconds, compared exactly)
    control_period_us: int = CONTROL_PERIOD_US
    cmd_vel_timeout_us: int = 500 * US_PER_MS
    watchdog_timeout_us: int = 1000 * US_PER_MS
    estop_debounce_us: int = 50 * US_PER_MS
    recovery_timeout_us: int = 10 * US_PER_S
    # relay operate ~5 ms / release ~3 ms (docs/hardware.md); 20 ms leaves margin for bounce
    relay_settle_us: int = 20 * US_PER_MS
    relay_fault_limit: int = 3
    nfault_debounce_cycles: int = 3
    power_monitor_fail_cycles: int = 3

    # E-stop input polarity: the level DigitalIn.read() returns while the button is pressed
    estop_pressed_level: bool = True

    # speed limiting and the open-loop duty map
    thermal_warning_speed_factor: float = 0.5
    # open-loop duty map: rim speed at full duty on the nominal 7.4 V pack (45 rad/s x 30 mm)
    motor_max_rim_speed_mps: float = 1.35

    # thermal model of the DRV8833 pair (docs/safety.md, SAFE-THERMAL)
    thermal_ambient_c: float = 25.0
    thermal_gain_c_per_a2: float = 5.6
    thermal_tau_s: float = 8.0
    thermal_warning_c: float = 70.0
    thermal_warning_clear_c: float = 60.0
    thermal_critical_c: float = 85.0
    thermal_critical_clear_c: float = 75.0

    # instantaneous power-stage limits (INA219 on the battery side of the relay); 5 A is above
    # all four motors stalled at full duty (4 x 1.0 A), so only a short or a fault trips it
    overcurrent_limit_a: float = 5.0
    brownout_v: float = 6.0
    brownout_clear_v: float = 6.4

    # channels (names as in firmware_ref/Kconfig, so one sdkconfig drives everything)
    allow_plaintext_ctrl: bool = False
    authority_idle_timeout_us: int = 30 * US_PER_S
    dtls_port: int = 5684
    dtls_max_sessions: int = 4
    dtls_resume_window_us: int = 60 * US_PER_S
    udp_command_port: int = 8888
    udp_telemetry_port: int = 9999
    telemetry_rate_hz: int = 20
    uart_baud: int = 921_600
    # test-only faults the firmware makes in itself on a DTLS TEST_HOOK request (a stalled
    # control loop); off in every shipped build
    test_hooks: bool = False

    def __post_init__(self) -> None:
        for name in (
            "control_period_us",
            "cmd_vel_timeout_us",
            "watchdog_timeout_us",
            "estop_debounce_us",
            "recovery_timeout_us",
            "authority_idle_timeout_us",
            "dtls_max_sessions",
            "telemetry_rate_hz",
            "uart_baud",
        ):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("relay_fault_limit", "nfault_debounce_cycles", "power_monitor_fail_cycles"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.relay_settle_us < 0:
            raise ConfigError(f"relay_settle_us cannot be negative, got {self.relay_settle_us}")
        if self.watchdog_timeout_us <= self.control_period_us:
            raise ConfigError(
                "watchdog_timeout_us must exceed control_period_us, or a healthy loop would trip it"
            )
        for name in (
            "thermal_warning_speed_factor",
            "motor_max_rim_speed_mps",
            "thermal_gain_c_per_a2",
            "thermal_tau_s",
            "overcurrent_limit_a",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {value}")
        if self.thermal_warning_speed_factor > 1:
            raise ConfigError("thermal_warning_speed_factor must be at most 1 (it only slows down)")
        if not (
            self.thermal_warning_clear_c < self.thermal_warning_c
            and self.thermal_critical_clear_c < self.thermal_critical_c
            and self.thermal_warning_c < self.thermal_critical_c
        ):
            raise ConfigError(
                "thermal thresholds need clear < set (warning and critical) and warning < critical"
            )
        if not self.brownout_v < self.brownout_clear_v:
            raise ConfigError("brownout_clear_v must be above brownout_v (hysteresis)")
        for name in ("dtls_port", "udp_command_port", "udp_telemetry_port"):
            port = getattr(self, name)
            if not 0 <= port <= 65535:
                raise ConfigError(f"{name} must be 0..65535, got {port}")

    def replace(self, **changes: Any) -> FirmwareConfig:
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_sdkconfig(cls, options: Mapping[str, OptionValue]) -> FirmwareConfig:
        """Build from sdkconfig options, keyed ``CONFIG_ROBOT_<FIELD>`` or ``ROBOT_<FIELD>``
        (``rig.sdkconfig.load_options`` gives the latter, typed); ``_MS``/``_S`` suffixes are
        converted to the ``_us`` fields.

        Options outside the ``ROBOT_`` menu (Wi-Fi) are not firmware timings and are skipped;
        an unknown ``ROBOT_*`` key is refused so a typo cannot silently keep a default.
        """
        known = {f.name for f in fields(cls)}
        changes: dict[str, Any] = {}
        for key, raw in options.items():
            bare = key.removeprefix("CONFIG_")
            if not bare.startswith("ROBOT_"):
                continue
            name = bare[len("ROBOT_") :].lower()
            scale = 1
            if name.endswith("_ms") and name[:-3] + "_us" in known:
                name, scale = name[:-3] + "_us", US_PER_MS
            elif name.endswith("_s") and name[:-2] + "_us" in known:
                name, scale = name[:-2] + "_us", US_PER_S
            if name not in known:
                raise ConfigError(f"unknown firmware option {key}; see firmware_ref/config.py")
            changes[name] = _parse_option(key, raw, getattr(cls, name), scale)
        return cls(**changes)

    @classmethod
    def from_sdkconfig_text(cls, text: str) -> FirmwareConfig:
        """Parse an sdkconfig file's ``KEY=value`` lines (``# KEY is not set`` means n)."""
        options: dict[str, OptionValue] = {}
        for line in text.splitlines():
            line = line.strip()
            if line.startswith("# CONFIG_") and line.endswith(" is not set"):
                options[line[2:].split()[0]] = "n"
            elif line and not line.startswith("#") and "=" in line:
                key, _, value = line.partition("=")
                options[key.strip()] = value.strip().strip('"')
        return cls.from_sdkconfig(options)


def _parse_option(key: str, raw: OptionValue, default: object, scale: int) -> object:
    try:
        if isinstance(default, bool):
            if isinstance(raw, bool):
                return raw
            if str(raw) not in ("y", "n", "1", "0"):
                raise ValueError(raw)
            return str(raw) in ("y", "1")
        if isinstance(default, int):
            value = raw if isinstance(raw, int) and not isinstance(raw, bool) else int(str(raw), 0)
            return value * scale
        return float(raw)
    except ValueError:
        raise ConfigError(f"{key}={raw!r} is not a valid {type(default).__name__}") from None


DEFAULT_CONFIG = FirmwareConfig()
