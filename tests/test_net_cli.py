"""`rig send` and `rig telemetry` against a loopback NetHost (click's CliRunner)."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from click.testing import CliRunner
from net_fakes import OPERATOR_ID, ROBOT_ID, FakeTarget, make_store

from firmware_ref.net.stack import NetConfig, NetStack
from rig.cli import cli
from rig.emulator.clocks import MonotonicClock
from rig.emulator.net_host import NetHost
from rig.links.telemetry import TelemetryListener


class Served:
    def __init__(self, tmp_path: Path, allow_plaintext: bool, telemetry_port: int | None) -> None:
        self.store = make_store()
        self.target = FakeTarget()
        stack = NetStack(
            MonotonicClock(),
            self.target,
            self.store,
            NetConfig(allow_plaintext_ctrl=allow_plaintext),
        )
        dest = None if telemetry_port is None else ("127.0.0.1", telemetry_port)
        self.host = NetHost(stack, telemetry_dest=dest, lock=threading.RLock()).start()
        self.creds = tmp_path / "creds.json"
        self.creds.write_text(
            json.dumps(
                {
                    "identities": [
                        {"identity": ROBOT_ID, "key": self.store[ROBOT_ID].hex(), "role": "robot"},
                        {
                            "identity": OPERATOR_ID,
                            "key": self.store[OPERATOR_ID].hex(),
                            "role": "operator",
                        },
                    ],
                    "host": "127.0.0.1",
                    "dtls_port": self.host.dtls_port,
                }
            )
        )

    def close(self) -> None:
        self.host.stop()
        assert self.host.error is None


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    s = Served(tmp_path, allow_plaintext=False, telemetry_port=None)
    yield s
    s.close()


def run(*args: str) -> tuple[int, str]:
    """Exit code and stdout (summaries go to stderr, so --json output stays pure JSON)."""
    result = CliRunner().invoke(cli, list(args))
    return result.exit_code, result.stdout


def test_send_velocity_over_dtls(served: Served) -> None:
    code, out = run("send", "velocity", "2.0", "--credentials", str(served.creds))
    assert code == 0, out
    assert "handshake" in out and OPERATOR_ID in out
    assert "CLAMPED (holds authority)" in out
    assert served.target.calls[0][:3] == ("cmd_vel", f"dtls:{OPERATOR_ID}", 2.0)
    for key in served.store.values():
        assert key.hex() not in out


def test_send_json_stream_and_cipher(served: Served) -> None:
    code, out = run(
        "send", "velocity", "0.2", "0", "0.1", "--credentials", str(served.creds),
        "--role", "robot", "--cipher", "aes256", "--repeat", "3", "--interval-ms", "10", "--json",
    )  # fmt: skip
    assert code == 0, out
    replies = [json.loads(line) for line in out.splitlines()]
    assert [r["result"] for r in replies] == ["ACCEPTED"] * 3
    assert all(r["holds_authority"] for r in replies)
    assert len(served.target.calls) == 3


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("send", "velocity"), "takes 1 to 3 numbers"),
        (("send", "release", "1"), "takes 0 numbers"),
        (("send", "ping"), "--credentials FILE is required"),
    ],
)
def test_send_usage_errors(args: tuple[str, ...], message: str) -> None:
    result = CliRunner().invoke(cli, list(args))
    assert result.exit_code != 0
    assert message in str(result.exception) + result.output


def test_send_with_a_wrong_key_fails_with_one_line(served: Served, tmp_path: Path) -> None:
    bad = json.loads(served.creds.read_text())
    bad["identities"][1]["key"] = "00" * 32
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    result = CliRunner().invoke(cli, ["send", "ping", "--credentials", str(path)])
    assert result.exit_code != 0
    assert "handshake" in str(result.exception)
    assert "00" * 32 not in str(result.exception)


def test_send_plaintext_is_refused_by_default(served: Served) -> None:
    result = CliRunner().invoke(
        cli,
        ["send", "velocity", "0.5", "--plaintext", "--port", str(served.host.command_port),
         "--timeout", "0.2"],
    )  # fmt: skip
    assert result.exit_code != 0
    assert "CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL" in str(result.exception)
    assert served.target.calls == []


def test_send_plaintext_when_enabled(tmp_path: Path) -> None:
    s = Served(tmp_path, allow_plaintext=True, telemetry_port=None)
    try:
        code, out = run("send", "velocity", "3", "--plaintext", "--port", str(s.host.command_port))
        assert code == 0, out
        assert "CLAMPED" in out
    finally:
        s.close()


def test_telemetry_command_prints_and_measures(tmp_path: Path) -> None:
    with TelemetryListener("127.0.0.1", 0) as probe:
        port = probe.port
    s = Served(tmp_path, allow_plaintext=False, telemetry_port=port)
    try:
        code, out = run("telemetry", "--port", str(port), "--count", "2", "--json")
        assert code == 0, out
        lines = [json.loads(line) for line in out.splitlines()]
        assert len(lines) == 2
        assert lines[0]["state"] == "SAFETY_NORMAL"
        code, out = run("telemetry", "--port", str(port), "--count", "1")
        assert code == 0 and "SAFETY_NORMAL" in out
        code, out = run("telemetry", "--port", str(port), "--rate", "--duration", "0.5")
        assert code == 0 and "Hz" in out
    finally:
        s.close()


def test_telemetry_command_with_nothing_arriving() -> None:
    with TelemetryListener("127.0.0.1", 0) as probe:
        port = probe.port
    result = CliRunner().invoke(cli, ["telemetry", "--port", str(port), "--timeout", "0.2"])
    assert result.exit_code != 0
    assert "no telemetry" in str(result.exception)


def test_send_accepts_negative_velocities(served: Served) -> None:
    code, out = run("send", "velocity", "-0.5", "0", "-0.2", "--credentials", str(served.creds))
    assert code == 0, out
    assert served.target.calls[0][2:] == (-0.5, 0.0, pytest.approx(-0.2))
