"""End to end over the emulator's UART pty: the emulated board with its micro-ROS node, the
rig's SerialAgent on the pty through pyserial, real time, paced at 921600 baud; and the
acceptance contract (`rig uros topics` / `rig uros echo ... --json`) against `rig emulate`."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from emulators import strongest_duty, uros_board

from firmware_ref.safety.state import SafetyState
from rig.emulator.api_ops import make_handlers
from rig.emulator.board import EmulatedBoard
from rig.uros.agent import BackgroundAgent, NoClient, SerialAgent, UnknownName, UrosError

S = SafetyState
TOPICS = {
    "/ultrasonic/front": "sensor_msgs/msg/Range",
    "/imu/data": "sensor_msgs/msg/Imu",
    "/odom": "nav_msgs/msg/Odometry",
    "/emergency_stop_state": "std_msgs/msg/Bool",
    "/safety_state": "std_msgs/msg/String",
    "/cmd_vel": "geometry_msgs/msg/Twist",
}


@pytest.fixture(scope="module")
def board(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmulatedBoard]:
    with uros_board(tmp_path_factory.mktemp("uros-e2e")) as b:
        yield b


def state(board: EmulatedBoard) -> SafetyState:
    with board.lock:
        assert board.firmware is not None
        return board.firmware.core.state


# Real-time deadlines for conditions: generous, so a loaded CI runner (the board, the pty and
# the agent share two cores with everything else) still passes; a healthy run takes far less.
# The exact timings are proven on the stepped clock by the suites.
LONG_S = 30.0


def wait(predicate: object, timeout_s: float) -> bool:
    assert callable(predicate)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return False


def starts_normal(board: EmulatedBoard) -> bool:
    """Bring the module's real-time board to SAFETY_NORMAL for the next test. A starved host
    can hold the board's loop past the 1000 ms watchdog (a real E-stop, as on a real board);
    recover from that the operator's way, reset then confirm, instead of failing a test that
    is about something else."""
    if wait(lambda: state(board) is S.SAFETY_NORMAL, 2.0):
        return True
    def reset() -> None:
        assert board.firmware is not None
        board.firmware.core.safety_reset("test")

    def confirm() -> None:
        assert board.firmware is not None
        board.firmware.core.safety_confirm_reset("test")

    for _ in range(3):
        board.executor.call(reset)
        if wait(lambda: state(board) is S.SAFETY_RECOVERY_PENDING, LONG_S / 3):
            board.executor.call(confirm)
        if wait(lambda: state(board) is S.SAFETY_NORMAL, LONG_S / 3):
            return True
    return False


@pytest.mark.req("NET-UROS")
def test_topics_and_services_over_the_pty(board: EmulatedBoard) -> None:
    with SerialAgent(board.ready()["uart"]) as agent:
        # settles, rather than running out its time: the node's fragmented /odom every
        # 100 ms, half read at some pump, once kept it from settling (each wait took 6 s)
        assert agent.wait_for_graph(LONG_S)
        assert {t.name: t.type for t in agent.topics()} == TOPICS
        assert [s.name for s in agent.services()] == [
            "/safety/confirm_reset",
            "/safety/get_speed_limit",
            "/safety/reset",
            "/safety/set_speed_limit",
        ]
        for topic in TOPICS:
            if topic == "/cmd_vel":
                continue
            (sample,) = list(agent.echo(topic, 1, LONG_S))
            assert sample, topic
        assert agent.call("/safety/get_speed_limit", {}) == {
            "limit_mps": pytest.approx(1.0),
            "hard_cap_mps": pytest.approx(1.2),
        }
        with pytest.raises(UnknownName, match="known: /cmd_vel"):
            list(agent.echo("/nope", 1, 1.0))
        stats = agent.link_stats()
        assert stats["crc_errors"] == 0 and stats["frames_in"] > 20
        assert 0 < stats["utilisation_in"] < 1


def test_the_bench_api_reports_the_nodes_session(board: EmulatedBoard) -> None:
    counters = make_handlers(board)["counters"]
    with SerialAgent(board.ready()["uart"]) as agent:
        agent.wait_for_graph()
        uros = counters({})["uros"]
        assert uros["session"] == "established" and uros["ready"] is True
        assert uros["logins"] >= 1 and uros["boots"] >= 1
    assert set(uros) == {
        "session", "ready", "logins", "lost", "boots", "discarded_chains", "node_errors",
        "last_error",
    }  # nothing secret


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@pytest.mark.req("SAFE-RECOVERY")
def test_drive_timeout_estop_and_confirm_over_the_pty(board: EmulatedBoard) -> None:
    assert starts_normal(board)
    with SerialAgent(board.ready()["uart"]) as agent:
        agent.wait_for_graph()
        for _ in range(5):
            last = time.monotonic()  # the board takes this sample at this time or later
            agent.publish("/cmd_vel", {"linear": {"x": 0.4}})
            agent.run_for(0.1)
        assert strongest_duty(board) > 0.1
        timeouts = board.firmware.core.counters.cmd_vel_timeouts if board.firmware else 0
        assert agent.run_until(lambda: strongest_duty(board) == 0.0, LONG_S)
        # not before 500 ms after the last command reached the board, which was no earlier
        # than ``last`` (a starved run_for may have taken far more than its 0.1 s); how much
        # later depends on the host's load, so only the stepped suites bound it from above
        assert time.monotonic() - last >= 0.5 - 0.01
        assert board.firmware is not None
        assert board.firmware.core.counters.cmd_vel_timeouts == timeouts + 1
        with board.lock:
            board.sim.press_button()
        assert agent.run_until(lambda: state(board) is S.SAFETY_ESTOPPED, LONG_S)
        estop = list(agent.echo("/emergency_stop_state", 1, LONG_S))
        assert estop == [{"data": True}]
        agent.publish("/cmd_vel", {"linear": {"x": 0.4}})
        agent.run_for(0.1)
        assert strongest_duty(board) == 0.0
        with board.lock:
            board.sim.release_button()
        assert agent.run_until(lambda: state(board) is S.SAFETY_RECOVERY_PENDING, LONG_S)
        assert agent.call("/safety/confirm_reset", {}) == {"success": True, "message": "accepted"}
        assert state(board) is S.SAFETY_NORMAL
        assert list(agent.echo("/safety_state", 1, LONG_S)) == [{"data": "SAFETY_NORMAL"}]


@pytest.mark.req("NET-UROS")
def test_agent_restart_and_board_reboot_are_recovered(board: EmulatedBoard) -> None:
    uart = board.ready()["uart"]
    with SerialAgent(uart) as agent:
        agent.wait_for_graph()
    time.sleep(0.5)  # the node keeps publishing to nobody
    started = time.monotonic()
    with SerialAgent(uart) as agent:
        agent.wait_for_graph(settle_s=0.05)
        assert time.monotonic() - started < LONG_S
        assert len(agent.topics()) == 6
        first = next(iter(agent.agent.sessions.values())).key
        board.executor.call(board.power_cycle)
        assert agent.run_until(
            lambda: (
                any(s.key != first for s in agent.agent.sessions.values())
                and agent.stats.entities_created >= 46
            ),
            LONG_S,
        )
        assert [s.key != first for s in agent.agent.sessions.values()] == [True]
        assert list(agent.echo("/emergency_stop_state", 1, LONG_S))


@pytest.mark.req("NET-UROS")
@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
def test_bit_errors_on_the_pty_are_repaired(board: EmulatedBoard) -> None:
    assert board.uart is not None
    assert starts_normal(board)
    with SerialAgent(board.ready()["uart"]) as agent:
        agent.wait_for_graph()
        board.uart.set_faults(bit_error_rate=0.00125)  # one bit in 1 % of the bytes
        try:
            # a full history under noise refuses a sample: the next period tries again. Count
            # periods until ten have driven the motors, with a wall deadline rather than a fixed
            # number of periods (a starved runner delays the real-clock board, not the link)
            moved = periods = 0
            deadline = time.monotonic() + LONG_S
            while moved < 10 and time.monotonic() < deadline:
                with contextlib.suppress(UrosError):
                    agent.publish("/cmd_vel", {"linear": {"x": 0.3}}, timeout_s=0.5)
                agent.run_for(0.1)
                periods += 1
                moved += strongest_duty(board) > 0
            assert moved >= 10, f"the motors moved in {moved} of {periods} periods"
            assert list(agent.echo("/safety_state", 1, LONG_S)) == [{"data": "SAFETY_NORMAL"}]
            stats = agent.link_stats()
            assert stats["crc_errors"] > 0
        finally:
            board.uart.set_faults()
        assert agent.run_until(lambda: strongest_duty(board) == 0.0, LONG_S)


def test_no_client_is_a_clear_error() -> None:
    master, slave = os.openpty()
    try:
        with SerialAgent(os.ttyname(slave)) as agent, pytest.raises(NoClient, match="rig emulate"):
            agent.wait_for_graph(0.3)
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.slow
@pytest.mark.req("NET-UROS")
def test_cli_contract_against_rig_emulate(tmp_path: Path) -> None:
    rig = [sys.executable, "-m", "rig"]
    emu = subprocess.Popen(
        [*rig, "emulate", "--state-dir", str(tmp_path), "--port-base", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert emu.stdout is not None
        ready = json.loads(emu.stdout.readline())
        uart = ready["uart"]
        topics = subprocess.run(
            [*rig, "uros", "topics", "--port", uart], capture_output=True, text=True, timeout=30
        )
        assert topics.returncode == 0, topics.stderr
        assert "/ultrasonic/front [sensor_msgs/msg/Range]" in topics.stdout
        assert "/cmd_vel [geometry_msgs/msg/Twist] publishers: 0 subscribers: 1" in topics.stdout
        echo = subprocess.run(
            [*rig, "uros", "echo", "/ultrasonic/front", "--port", uart, "--count", "5", "--json"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert echo.returncode == 0, echo.stderr
        lines = echo.stdout.strip().splitlines()
        assert len(lines) == 5
        samples = [json.loads(line) for line in lines]
        assert all(s["header"]["frame_id"] == "ultrasonic_front" for s in samples)
        assert all("range" in s and s["max_range"] == 4.0 for s in samples)
        bad = subprocess.run(
            [*rig, "uros", "call", "/safety/nope", "--port", uart],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert bad.returncode == 1
        assert bad.stderr.startswith("error: service /safety/nope is not offered")
        assert "Traceback" not in bad.stderr
    finally:
        emu.send_signal(signal.SIGINT)
        assert emu.wait(10) == 0


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
def test_a_link_pause_stops_the_motors_by_the_timeout_and_driving_resumes(
    board: EmulatedBoard,
) -> None:
    assert board.uart is not None
    assert starts_normal(board)
    with SerialAgent(board.ready()["uart"]) as agent:
        agent.wait_for_graph()
        for _ in range(3):
            sent = time.monotonic()
            agent.publish("/cmd_vel", {"linear": {"x": 0.3}})
            agent.run_for(0.1)
        assert strongest_duty(board) > 0
        # the cable stops carrying anything for 2.5 s: five cmd_vel timeouts, so even a
        # loaded host sees the motors stop while it lasts
        pause_s = 2.5
        board.uart.set_faults(pause_ms=pause_s * 1000)
        paused = time.monotonic()
        stopped_at = None
        while stopped_at is None and time.monotonic() - paused < pause_s - 0.2:
            # the agent keeps sending; nothing arrives while the link is paused
            with contextlib.suppress(UrosError):
                agent.publish("/cmd_vel", {"linear": {"x": 0.3}}, timeout_s=0.05)
            agent.run_for(0.05)
            if strongest_duty(board) == 0.0:
                stopped_at = time.monotonic()
        assert stopped_at is not None, "the motors kept running while the link was paused"
        # not before 500 ms after the last command that got through (sent before the pause)
        assert stopped_at - sent >= 0.5
        assert agent.run_until(lambda: time.monotonic() - paused > pause_s + 0.2, LONG_S)
        # driving resumes once the link is back (the session may have to catch up first)
        resume_by = time.monotonic() + LONG_S
        while strongest_duty(board) == 0.0 and time.monotonic() < resume_by:
            with contextlib.suppress(UrosError):
                agent.publish("/cmd_vel", {"linear": {"x": 0.3}}, timeout_s=0.5)
            agent.run_for(0.1)
        assert strongest_duty(board) > 0


@pytest.mark.req("NET-UROS")
def test_background_agent_keeps_latest_samples_and_serves_calls(board: EmulatedBoard) -> None:
    assert starts_normal(board)
    with BackgroundAgent(SerialAgent(board.ready()["uart"])) as bg:
        bg.wait_for_graph()
        now = time.monotonic()
        assert bg.wait_for("/safety_state", now, LONG_S) == {"data": "SAFETY_NORMAL"}
        assert bg.wait_for("/imu/data", now, LONG_S)["header"]["frame_id"] == "imu_link"
        assert bg.publish("/cmd_vel", {"linear": {"x": 0.3}}) == 1
        assert wait(lambda: strongest_duty(board) > 0, LONG_S)
        assert bg.call("/safety/get_speed_limit", {})["hard_cap_mps"] == pytest.approx(1.2)
        assert wait(lambda: strongest_duty(board) == 0.0, LONG_S)
        assert bg.link_stats()["frames_in"] > 0
        assert bg.error is None
