"""The shared ``--target`` of rig send / telemetry / uros and provision-keys, and what the
commands say when they finish or are refused (against a loopback NetHost)."""

from __future__ import annotations

import json
import struct
from dataclasses import replace
from pathlib import Path

import pytest
from click.testing import CliRunner
from net_fakes import ROBOT_ID
from test_net_cli import Served

from provisioning.target import parse_target
from rig.cli import cli
from rig.commands._wire import f32
from rig.commands.bench import format_measurement
from rig.commands.send import refusal_message
from rig.commands.uros import ros_service_type, round_to_wire
from rig.errors import UsageError
from rig.links import control_codec as cp
from rig.links.dtls_client import DtlsControlClient, load_credentials
from rig.links.telemetry import TelemetryListener
from rig.target import parse_board_spec


def ready_file(tmp_path: Path, s: Served, telemetry_port: int = 9) -> Path:
    """A ready line naming the served ports (as `rig emulate` prints it)."""
    path = tmp_path / "bot.json"
    path.write_text(json.dumps({
        "mac": "7C:DF:A1:00:12:34", "uart": "/dev/null", "rom": "socket://127.0.0.1:9",
        "dtls_port": s.host.dtls_port, "command_port": s.host.command_port,
        "telemetry_port": telemetry_port, "control": "127.0.0.1:9", "host": "127.0.0.1",
    }) + "\n")
    return path


def test_send_takes_the_dtls_port_from_the_target(tmp_path: Path) -> None:
    s = Served(tmp_path, allow_plaintext=False, telemetry_port=None)
    try:
        creds = json.loads(s.creds.read_text())
        creds["dtls_port"] = 9  # the file's port is stale: --target must win
        s.creds.write_text(json.dumps(creds))
        ready = ready_file(tmp_path, s)
        result = CliRunner().invoke(cli, ["send", "velocity", "0.2", "--credentials",
                                          str(s.creds), "--target", f"emu-attach:{ready}"])
        assert result.exit_code == 0, result.output
        assert f"127.0.0.1:{s.host.dtls_port}" in result.output
        assert s.target.calls[0][0] == "cmd_vel"
    finally:
        s.close()


def test_send_exits_non_zero_and_names_the_authority_holder(tmp_path: Path) -> None:
    s = Served(tmp_path, allow_plaintext=False, telemetry_port=None)
    holder = DtlsControlClient.from_credentials(load_credentials(s.creds), role="robot",
                                                timeout_s=5.0)
    try:
        holder.connect()
        assert holder.velocity(0.1).result is cp.ResultCode.ACCEPTED
        result = CliRunner().invoke(cli, ["send", "velocity", "0.2", "--credentials",
                                          str(s.creds), "--role", "operator"])
        assert result.exit_code == 1
        assert "NOT_AUTHORITY" in result.output
        assert f"authority is held by {ROBOT_ID}" in str(result.exception)
    finally:
        holder.close()
        s.close()


def test_refusal_message_names_holder_and_state() -> None:
    reply = cp.Reply(seq=7, request_type=cp.MessageType.VELOCITY,
                     result=cp.ResultCode.NOT_AUTHORITY, flags=cp.ReplyFlag(0),
                     state=cp.WireSafetyState.SAFETY_NORMAL, speed_limit_mps=0.8, token=0)
    assert "held by op-bob" in refusal_message("velocity", reply, "op-bob")
    assert "held by another session" in refusal_message("velocity", reply, None)
    stopped = replace(reply, result=cp.ResultCode.ESTOPPED,
                      state=cp.WireSafetyState.SAFETY_ESTOPPED)
    assert "SAFETY_ESTOPPED" in refusal_message("velocity", stopped, None)


def test_telemetry_listens_on_the_targets_port_and_prints_a_summary(tmp_path: Path) -> None:
    with TelemetryListener("127.0.0.1", 0) as probe:
        port = probe.port
    s = Served(tmp_path, allow_plaintext=False, telemetry_port=port)
    try:
        ready = ready_file(tmp_path, s, telemetry_port=port)
        result = CliRunner().invoke(cli, ["telemetry", "--target", f"emu-attach:{ready}",
                                          "--count", "3", "--json"])
        assert result.exit_code == 0, result.output
        lines = [json.loads(x) for x in result.output.splitlines() if x.startswith("{")]
        assert len(lines) == 3
        assert set(lines[0]["wifi"]) == {"state", "ssid", "rssi_dbm"}
        assert "3 datagrams received" in result.output  # the summary line (stderr)
    finally:
        s.close()


def test_telemetry_ctrl_c_prints_a_summary_not_aborted(monkeypatch: pytest.MonkeyPatch) -> None:
    def interrupted(self: TelemetryListener, timeout_s: float = 1.0) -> cp.Telemetry | None:
        raise KeyboardInterrupt

    monkeypatch.setattr(TelemetryListener, "receive", interrupted)
    result = CliRunner().invoke(cli, ["telemetry", "--port", "0"])
    assert result.exit_code == 0, result.output
    assert "Aborted" not in result.output
    assert "interrupted: 0 datagrams" in result.output


def test_a_bad_target_is_one_usage_line(tmp_path: Path) -> None:
    result = CliRunner().invoke(cli, ["uros", "topics", "--target", "serial:/dev/x"])
    assert isinstance(result.exception, UsageError)
    assert "emu-attach:READY_FILE" in str(result.exception)
    result = CliRunner().invoke(cli, ["uros", "topics"])
    assert "give the UART" in str(result.exception)


@pytest.mark.parametrize("value", [0.8, 0.1, 1.2, 25.000883, 3.0e-5, -0.42, 0.0, 1e30])
def test_f32_is_the_shortest_decimal_with_the_same_float32(value: float) -> None:
    wire = struct.unpack("<f", struct.pack("<f", value))[0]  # 0.800000011920929
    shown = f32(wire)
    assert struct.pack("<f", shown) == struct.pack("<f", wire)
    assert len(repr(shown)) <= len(repr(value))


def test_f32_rounds_what_the_wire_carried() -> None:
    assert f32(struct.unpack("<f", struct.pack("<f", 0.8))[0]) == 0.8
    assert f32(float("inf")) == float("inf")


def test_services_by_ros_2_name_and_float32_fields_rounded() -> None:
    assert ros_service_type("std_srvs::srv::dds_::Trigger_Request_") == "std_srvs/srv/Trigger"
    assert ros_service_type("pkg_x::srv::dds_::Unknown_Request_") == "pkg_x/srv/Unknown"
    from firmware_ref.xrce.types import MESSAGE_TYPES

    rng = MESSAGE_TYPES["sensor_msgs/msg/Range"]
    wire = struct.unpack("<f", struct.pack("<f", 0.2617994))[0]
    out = round_to_wire({"field_of_view": wire, "header": {"frame_id": "x"}}, rng)
    assert out["field_of_view"] == 0.2617994


def test_bench_table_shows_the_tolerance() -> None:
    m = {"value": 54.2, "unit": "ms", "spec": 50.0, "tolerance": 10.0}
    assert format_measurement(m) == "54.2 ms (spec 50 +- 10)"
    assert format_measurement({**m, "tolerance": None}) == "54.2 ms (spec 50)"


@pytest.mark.parametrize("spec", [
    "uart=/dev/ttyUSB0,host=10.0.0.7,rom=/dev/ttyUSB1",
    "uart=/dev/ttyUSB0,host=10.0.0.7,rom=/dev/ttyUSB1,dtls_port=6000,mac=AA:BB:CC:DD:EE:01",
    "uart=/dev/ttyUSB0,host=10.0.0.7",
])
def test_provision_keys_reads_a_board_target_as_the_rig_does(spec: str) -> None:
    rig_view = parse_board_spec(spec)
    prov = parse_target(f"board:{spec}")
    assert (prov.rom, prov.host, prov.dtls_port) == (rig_view.rom, rig_view.host,
                                                     rig_view.dtls_port)
    assert prov.mac == (rig_view.mac or None)
    assert not prov.emulator


def test_provision_keys_reads_the_ready_line(tmp_path: Path) -> None:
    s = Served(tmp_path, allow_plaintext=False, telemetry_port=None)
    try:
        prov = parse_target(f"emu-attach:{ready_file(tmp_path, s)}")
        assert prov.rom == "socket://127.0.0.1:9" and prov.dtls_port == s.host.dtls_port
        assert prov.emulator
    finally:
        s.close()




# -- where provision-keys puts secrets nobody named a path for ------------------------------


def _prov(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    from provisioning.cli import main

    try:
        main(list(argv))
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out + err


def test_the_default_image_lands_in_a_private_folder_outside_the_checkout(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    home = tmp_path / "keys"
    monkeypatch.setenv("PROVISION_KEYS_HOME", str(home))
    monkeypatch.chdir(tmp_path)
    code, text = _prov(capsys, "--dry-run", "--mac", "AA:BB:CC:DD:EE:FE")
    assert code == 0, text
    image = home / "robot-AABBCCDDEEFE-nvs.bin"
    assert image.is_file() and str(image) in text
    assert home.stat().st_mode & 0o777 == 0o700
    assert image.stat().st_mode & 0o777 == 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keys"]  # nothing in the cwd


def test_a_secrets_folder_other_users_can_read_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    home = tmp_path / "keys"
    home.mkdir(mode=0o755)
    home.chmod(0o755)
    monkeypatch.setenv("PROVISION_KEYS_HOME", str(home))
    code, text = _prov(capsys, "--dry-run", "--mac", "AA:BB:CC:DD:EE:FE")
    assert code != 0
    assert "open to other users" in text and list(home.iterdir()) == []


def test_inspect_says_whether_reading_the_rom_port_stops_the_board() -> None:
    from provisioning.cli import _reset_note

    assert "boots again" in _reset_note("socket://127.0.0.1:5", True, "no-reset")
    assert "stays there until reset" in _reset_note("/dev/ttyUSB0", False, "default-reset")
    assert "resets it into" in _reset_note("/dev/ttyUSB0", None, "default-reset")


def test_gitignore_covers_the_secret_defaults(tmp_path: Path) -> None:
    import subprocess

    root = Path(__file__).resolve().parents[1]
    names = ["robot.json", "credentials.json", "nvs.bin", "secrets/a.json",
             "robot-AABBCCDDEEFE-nvs.bin", "rig-console-20260101-000000.log"]
    out = subprocess.run(["git", "-C", str(root), "check-ignore", *names],
                         capture_output=True, text=True, check=False).stdout.split()
    assert sorted(out) == sorted(names)


def test_send_finds_the_credentials_provision_keys_saved_for_the_target(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    s = Served(tmp_path, allow_plaintext=False, telemetry_port=None)
    try:
        home = tmp_path / "keys"
        home.mkdir(mode=0o700)
        (home / "robot-7CDFA1001234.json").write_text(s.creds.read_text())  # the ready MAC's
        monkeypatch.setenv("PROVISION_KEYS_HOME", str(home))
        ready = ready_file(tmp_path, s)
        result = CliRunner().invoke(cli, ["send", "velocity", "0.2", "--target",
                                          f"emu-attach:{ready}"])
        assert result.exit_code == 0, result.output
        assert "ACCEPTED" in result.output
        monkeypatch.setenv("PROVISION_KEYS_HOME", str(tmp_path / "none"))
        result = CliRunner().invoke(cli, ["send", "velocity", "0.2", "--target",
                                          f"emu-attach:{ready}"])
        assert "--credentials FILE is required" in str(result.exception)
    finally:
        s.close()


def test_ctrl_c_is_one_line_not_aborted(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import rig.cli as rig_cli
    from rig.commands import emulate as emulate_cmd

    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(emulate_cmd, "build_options", interrupted)  # Ctrl-C during start-up
    monkeypatch.setattr("sys.argv", ["rig", "emulate", "--state-dir", "/nonexistent/x"])
    with pytest.raises(SystemExit) as exc:
        rig_cli.main()
    assert exc.value.code == 130
    err = capsys.readouterr().err
    assert "Aborted!" not in err and "interrupted" in err and "Traceback" not in err


def test_usage_errors_and_help_keep_their_status(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import rig.cli as rig_cli

    monkeypatch.setattr("sys.argv", ["rig", "send"])
    with pytest.raises(SystemExit) as exc:
        rig_cli.main()
    assert exc.value.code == 2 and "Missing argument" in capsys.readouterr().err
    monkeypatch.setattr("sys.argv", ["rig", "--help"])
    try:
        rig_cli.main()
    except SystemExit as done:
        assert done.code in (0, None)
    assert "Bench rig" in capsys.readouterr().out
