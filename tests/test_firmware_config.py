"""FirmwareConfig: defaults are the documented rules, sdkconfig values map onto fields, and
bad values are refused with a message naming the option."""

from __future__ import annotations

import pytest

from firmware_ref.config import CONTROL_PERIOD_US, ConfigError, FirmwareConfig
from rig.sdkconfig import load_options


def test_defaults_are_the_design_rules() -> None:
    cfg = FirmwareConfig()
    assert CONTROL_PERIOD_US == cfg.control_period_us == 10_000
    assert cfg.cmd_vel_timeout_us == 500_000
    assert cfg.watchdog_timeout_us == 1_000_000
    assert cfg.estop_debounce_us == 50_000
    assert cfg.recovery_timeout_us == 10_000_000
    assert cfg.authority_idle_timeout_us == 30_000_000
    assert cfg.relay_fault_limit == 3 and cfg.nfault_debounce_cycles == 3
    assert cfg.allow_plaintext_ctrl is False


def test_every_kconfig_option_maps_onto_a_field() -> None:
    cfg = FirmwareConfig.from_sdkconfig(load_options(None))
    assert cfg == FirmwareConfig()


def test_sdkconfig_text_with_units_and_bools() -> None:
    cfg = FirmwareConfig.from_sdkconfig_text(
        "CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y\n"
        "CONFIG_ROBOT_AUTHORITY_IDLE_TIMEOUT_MS=5000\n"
        "CONFIG_ROBOT_UDP_COMMAND_PORT=0\n"
        'CONFIG_WIFI_SSID="bench"\n'
    )
    assert cfg.allow_plaintext_ctrl is True
    assert cfg.authority_idle_timeout_us == 5_000_000
    assert cfg.udp_command_port == 0


def test_not_set_means_off() -> None:
    text = "# CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL is not set\n"
    assert FirmwareConfig.from_sdkconfig_text(text).allow_plaintext_ctrl is False


def test_unknown_robot_option_is_refused() -> None:
    with pytest.raises(ConfigError, match="unknown firmware option CONFIG_ROBOT_CMDVEL_TMO"):
        FirmwareConfig.from_sdkconfig({"CONFIG_ROBOT_CMDVEL_TMO": "1"})


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"control_period_us": 0}, "control_period_us must be positive"),
        ({"watchdog_timeout_us": 10_000}, "must exceed control_period_us"),
        ({"thermal_warning_c": 90.0}, "thermal thresholds"),
        ({"brownout_clear_v": 5.0}, "hysteresis"),
        ({"udp_telemetry_port": 70000}, "0..65535"),
        ({"thermal_warning_speed_factor": 2.0}, "at most 1"),
    ],
)
def test_out_of_range_values_are_refused(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        FirmwareConfig().replace(**changes)


def test_a_non_number_is_refused_with_the_key() -> None:
    with pytest.raises(ConfigError, match="CONFIG_ROBOT_DTLS_PORT='abc'"):
        FirmwareConfig.from_sdkconfig({"CONFIG_ROBOT_DTLS_PORT": "abc"})
