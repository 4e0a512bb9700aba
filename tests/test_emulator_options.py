"""`rig emulate` option handling: port plans, sdkconfig to firmware and network options."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_ref.hal import US_PER_MS
from firmware_ref.settings import PersistedSettings
from rig.commands.emulate import build_options
from rig.emulator.board import EmulatorError, PortPlan, net_config_for
from rig.errors import UserError

NO_PORTS: dict[str, int | None] = {
    "dtls": None, "command": None, "telemetry": None, "rom": None, "control": None,
}


def test_port_base_layout() -> None:
    assert PortPlan.from_base(40000) == PortPlan(40000, 40001, 40002, 40003, 40004)
    assert PortPlan.from_base(0) == PortPlan(0, 0, 0, 0, 0)
    with pytest.raises(EmulatorError, match="no room"):
        PortPlan.from_base(65532)


def test_default_ports_are_the_boards_and_flags_override(tmp_path: Path) -> None:
    opts = build_options(tmp_path, None, "real", None, NO_PORTS, None, None, True, 0)
    assert (opts.ports.dtls, opts.ports.command, opts.ports.telemetry) == (5684, 8888, 9999)
    opts = build_options(tmp_path, None, "stepped", 41000, {**NO_PORTS, "rom": 42000}, None,
                         None, True, 0)
    assert opts.ports == PortPlan(41000, 41001, 41002, 42000, 41004)
    with pytest.raises(UserError, match="same port"):
        build_options(tmp_path, None, "real", None, {**NO_PORTS, "rom": 5684}, None, None,
                      True, 0)


def test_sdkconfig_reaches_firmware_and_network_options(tmp_path: Path) -> None:
    sdk = tmp_path / "sdkconfig"
    sdk.write_text(
        "CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y\n"
        "CONFIG_ROBOT_AUTHORITY_IDLE_TIMEOUT_MS=5000\n"
        "CONFIG_ROBOT_DTLS_MAX_SESSIONS=2\n"
        "CONFIG_ROBOT_TELEMETRY_RATE_HZ=10\n"
        "CONFIG_ROBOT_DTLS_PORT=15684\n"
    )
    opts = build_options(tmp_path, None, "real", None, NO_PORTS, sdk, None, True, 0)
    assert opts.config.allow_plaintext_ctrl and opts.ports.dtls == 15684
    net = net_config_for(opts.config, PersistedSettings(allowlist=("op-a",)))
    assert net.allow_plaintext_ctrl
    assert net.authority.idle_timeout_us == 5000 * US_PER_MS
    assert net.authority.allowlist == frozenset({"op-a"})
    assert net.dtls.max_sessions == 2 and net.dtls.max_handshakes == 2
    assert net.dtls.telemetry_period_us == net.udp_telemetry_period_us == 100 * US_PER_MS
    assert net_config_for(opts.config, PersistedSettings()).authority.allowlist is None


def test_bad_sdkconfig_values_are_refused_by_name(tmp_path: Path) -> None:
    sdk = tmp_path / "sdkconfig"
    sdk.write_text("CONFIG_ROBOT_DTLS_MAX_SESSIONS=banana\n")
    with pytest.raises(UserError, match="DTLS_MAX_SESSIONS"):
        build_options(tmp_path, None, "real", None, NO_PORTS, sdk, None, True, 0)
    with pytest.raises(UserError, match="does not exist"):
        build_options(tmp_path, None, "real", None, NO_PORTS, tmp_path / "nope", None, True, 0)
