"""`rig uros` through click against an in-process emulated board's pty: every subcommand's
output and exit status, and one-line errors for bad input."""

from __future__ import annotations

import json
from collections.abc import Iterator

import pytest
from click.testing import CliRunner

from rig.cli import cli
from rig.commands.uros import parse_args
from rig.emulator.api_ops import make_handlers
from rig.emulator.board import EmulatedBoard, EmulatorOptions, PortPlan
from rig.emulator.uros_service import UrosService
from rig.errors import UsageError, UserError


@pytest.fixture(scope="module")
def uart(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    options = EmulatorOptions(
        tmp_path_factory.mktemp("uros-cli"), clock="real", ports=PortPlan.from_base(0)
    )
    board = EmulatedBoard(options, services=[UrosService()])
    board.start(make_handlers(board))
    try:
        yield str(board.ready()["uart"])
    finally:
        board.stop()


def rig(*args: str) -> tuple[int, str]:
    """Exit status and output as `rig` (run_cli) would give them."""
    result = CliRunner().invoke(cli, list(args))
    if isinstance(result.exception, UserError):
        return result.exception.exit_code, f"error: {result.exception}"
    return result.exit_code, result.output


def test_parse_args_takes_yaml_and_json() -> None:
    assert parse_args("{linear: {x: 0.2}}") == {"linear": {"x": 0.2}}
    assert parse_args('{"limit_mps": 0.8}') == {"limit_mps": 0.8}
    assert parse_args("") == {}
    with pytest.raises(UsageError, match="mapping"):
        parse_args("[1, 2]")
    with pytest.raises(UsageError, match="cannot parse"):
        parse_args("{linear: [")


def test_topics_json(uart: str) -> None:
    code, out = rig("uros", "topics", "--port", uart, "--json")
    assert code == 0, out
    graph = json.loads(out)
    names = {t["name"]: t for t in graph["topics"]}
    assert names["/cmd_vel"]["dds_topic"] == "rt/cmd_vel"
    assert names["/cmd_vel"]["dds_type"] == "geometry_msgs::msg::dds_::Twist_"
    assert names["/imu/data"]["publishers"] == 1
    assert {s["name"] for s in graph["services"]} >= {"/safety/confirm_reset", "/safety/reset"}


def test_echo_yaml_and_json(uart: str) -> None:
    code, out = rig("uros", "echo", "/safety_state", "--port", uart, "--count", "1")
    assert code == 0, out
    assert out.strip() == "data: SAFETY_NORMAL\n---"
    code, out = rig("uros", "echo", "/odom", "--port", uart, "--count", "2", "--json")
    assert code == 0, out
    lines = [json.loads(line) for line in out.splitlines()]
    assert len(lines) == 2 and lines[0]["child_frame_id"] == "base_link"


def test_pub_and_call(uart: str) -> None:
    code, out = rig(
        "uros", "pub", "/cmd_vel", "{linear: {x: 0.2}}", "--port", uart, "-r", "20", "-n", "3"
    )
    assert code == 0, out
    assert out.count("to 1 reader(s)") == 3
    code, out = rig("uros", "call", "/safety/set_speed_limit", "{limit_mps: 0.9}", "--port", uart)
    assert code == 0, out
    assert "success: true" in out
    code, out = rig("uros", "call", "/safety/get_speed_limit", "--port", uart, "--json")
    assert code == 0, out
    assert json.loads(out) == {"limit_mps": pytest.approx(0.9), "hard_cap_mps": 1.2}


def test_stats(uart: str) -> None:
    code, out = rig("uros", "stats", "--port", uart, "--duration", "0.5", "--json")
    assert code == 0, out
    figures = json.loads(out)
    for key in ("frames_in", "bytes_in", "crc_errors", "retransmissions", "utilisation_in"):
        assert key in figures
    assert figures["crc_errors"] == 0 and 0 < figures["utilisation_in"] < 1


def test_errors_are_one_line(uart: str) -> None:
    code, out = rig("uros", "pub", "/cmd_vel", "{linear: {q: 1}}", "--port", uart)
    assert code == 1 and "unknown field(s) q" in out and "\n" not in out
    code, out = rig("uros", "echo", "/nope", "--port", uart, "--count", "1")
    assert code == 1 and "not in the client's graph" in out
    code, out = rig("uros", "topics", "--port", "/dev/does-not-exist")
    assert code == 1 and "cannot open the micro-ROS UART /dev/does-not-exist" in out
    code, out = rig("uros", "pub", "/cmd_vel", "{}", "--port", uart, "--rate", "0")
    assert code == 2 and "--rate" in out
