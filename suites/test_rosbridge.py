"""NET-ROSBRIDGE, the fourth channel: a rosbridge client of the companion (micro-ROS agent on
the board's UART plus the rosbridge WebSocket) gets the same safety as every other channel:
/cmd_vel clamped at the motors, the 500 ms cmd_vel timeout when it stops publishing or its
socket drops, E-stop state changes delivered to its subscription, and with the optional auth
on, nothing moves before a valid MAC.

Observed from outside: the duty at the motor terminals (the bench's duty meter) and the
rosbridge replies; timings from when the duty meter first saw the command applied, in board
time on a stepped emulator and wall time on a board."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from websockets.sync.client import ClientConnection, connect

from rig.companion.rosbridge import auth_mac
from rig.companion.server import CompanionThread
from rig.uros.agent import DEFAULT_BAUD
from suites.board_timing import stop_after_command
from suites.conftest import (
    CONTROL_PERIOD_MS,
    DEFAULT_LIMIT_MPS,
    FULL_DUTY_RIM_MPS,
    Stopwatch,
    applied_drive,
    drive,
    driven,
    timing_slack_ms,
    wait_until,
)

pytestmark = pytest.mark.req("NET-ROSBRIDGE")
# the motors are read at their terminals by the bench's duty meter
needs_duty = pytest.mark.needs("duty_meter")
CMD_VEL_TIMEOUT_MS = 500.0
DEADLINE_S = 30.0  # wall time for anything that crosses the pty on a busy host
SECRET = "bench-shared-secret"
BOARD_SERVICES = {"/safety/confirm_reset", "/safety/reset", "/safety/set_speed_limit",
                  "/safety/get_speed_limit"}  # docs/uros.md


class Bridge:
    """A plain rosbridge client (JSON over a WebSocket) that keeps board time moving while
    it waits, as a browser's messages arrive while the robot's clock runs."""

    def __init__(self, board: Any, url: str) -> None:
        self.target = board
        self.ws: ClientConnection = connect(url, open_timeout=DEADLINE_S, proxy=None,
                                            legacy=True)
        self.inbox: list[dict[str, Any]] = []

    def send(self, **msg: Any) -> None:
        self.ws.send(json.dumps(msg))

    def _read(self) -> None:
        try:
            frame = self.ws.recv(timeout=0.002)
        except TimeoutError:
            return
        self.inbox.append(json.loads(frame))

    def until(self, done: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + DEADLINE_S
        while not done():
            if time.monotonic() > deadline:
                raise AssertionError(f"{what} within {DEADLINE_S:g} s")
            self._read()
            self.target.wait(5)

    def take(self, op: str, what: str, **match: Any) -> dict[str, Any]:
        def found() -> dict[str, Any] | None:
            return next((m for m in self.inbox if m.get("op") == op
                         and all(m.get(k) == v for k, v in match.items())), None)

        self.until(lambda: found() is not None, f"no {what}")
        got = found()
        assert got is not None
        self.inbox.remove(got)
        return got

    def call(self, service: str, **args: Any) -> dict[str, Any]:
        call_id = f"call:{service}:{time.monotonic_ns()}"
        self.send(op="call_service", id=call_id, service=service, args=args)
        return self.take("service_response", f"reply from {service}", id=call_id)

    def wait_graph(self) -> None:
        def ready() -> bool:
            # the node creates its repliers last: the graph is whole once they are there
            topics = self.call("/rosapi/topics")["values"]["topics"]
            services = self.call("/rosapi/services")["values"]["services"]
            return ("/cmd_vel" in topics and "/emergency_stop_state" in topics
                    and set(services) >= BOARD_SERVICES)

        self.until(ready, "the board's whole graph did not reach the companion")

    def cmd_vel(self, vx: float) -> Stopwatch:
        """One moving /cmd_vel over rosbridge; keeps time moving until the direction senses
        see a motor driven. Returns a stopwatch started then on a stepped target (known to
        one 5 ms step), at the publish on a board (where seeing it may lag on a busy host;
        the publish never comes after the board took the command)."""
        sent = Stopwatch(self.target)
        self.send(op="publish", topic="/cmd_vel", msg={"linear": {"x": vx}})
        self.until(lambda: driven(self.target), "the rosbridge /cmd_vel never moved the motors")
        return Stopwatch(self.target) if self.target.stepped else sent

    def close(self) -> None:
        self.ws.close()


def _companion(board: Any, auth_secret: str | None = None) -> Iterator[tuple[Bridge, Any]]:
    thread = CompanionThread(board.info.uart, DEFAULT_BAUD, auth_secret=auth_secret)
    url = thread.start()
    bridge = Bridge(board, url)
    try:
        yield bridge, thread
    finally:
        bridge.close()
        thread.stop()


@pytest.fixture
def bridge(board: Any) -> Iterator[Bridge]:
    for b, _ in _companion(board):
        b.wait_graph()
        yield b


@pytest.mark.req("SAFE-CLAMP")
@needs_duty
def test_rosbridge_cmd_vel_above_limit_is_clamped(board: Any, bridge: Bridge,
                                                  measure: Any) -> None:
    bridge.cmd_vel(3.0)
    rim = applied_drive(board) * FULL_DUTY_RIM_MPS
    measure("rosbridge rim speed for a 3.0 m/s /cmd_vel", rim, DEFAULT_LIMIT_MPS, "m/s", 0.005)
    assert rim == pytest.approx(DEFAULT_LIMIT_MPS, abs=0.005)


def _stopped_after(board: Any, watch: Stopwatch) -> float:
    """When the motors stopped, from when the command was first seen at them."""
    # still driven a little before the timeout (by more on a board: the command may have
    # been seen at the motors late, after a slow duty read)
    board.wait(CMD_VEL_TIMEOUT_MS - 30 - timing_slack_ms(board) - watch.elapsed_ms)
    assert driven(board), "motors stopped before the cmd_vel timeout"
    waited = wait_until(board, lambda: not driven(board), CMD_VEL_TIMEOUT_MS + 80, clock=watch)
    assert waited is not None, "motors still running 580 ms after the last /cmd_vel"
    return waited


# a board times from the publish: the companion -> agent -> UART transit comes on top
ROSBRIDGE_TRANSIT_MS = 25.0


def _timeout_window(board: Any) -> tuple[float, float]:
    """Where the stop may be seen: the firmware times its 500 ms from receiving the command
    and acts on a 10 ms tick; on a stepped target the command was seen at the motors up to
    one tick after it was received (and one 5 ms step later); a board adds what the bench
    can resolve and the transit from the publish."""
    slack = timing_slack_ms(board)
    transit = 0.0 if board.stepped else ROSBRIDGE_TRANSIT_MS
    return (CMD_VEL_TIMEOUT_MS - CONTROL_PERIOD_MS - 5 - slack,
            CMD_VEL_TIMEOUT_MS + CONTROL_PERIOD_MS + slack + transit)


def _stop_time(board: Any, watch: Stopwatch) -> tuple[float, float, float]:
    """(when the motors stopped after the last command, the window it must lie in).

    Stepped: from when the command was seen at the motors, on the stepped clock. Board: the
    board's own age of its last command in the first telemetry datagram that shows the
    motors stopped (its clock, not the host's: a busy bench host reads the terminals late),
    to the spacing of the datagrams around the stop."""
    if board.stepped:
        return (_stopped_after(board, watch), *_timeout_window(board))
    stop = stop_after_command(board, CMD_VEL_TIMEOUT_MS)
    return (stop.at_ms, CMD_VEL_TIMEOUT_MS,
            CMD_VEL_TIMEOUT_MS + CONTROL_PERIOD_MS + stop.resolution_ms)


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@needs_duty
def test_rosbridge_client_that_stops_publishing_stops_the_robot(
    board: Any, bridge: Bridge, measure: Any
) -> None:
    watch = bridge.cmd_vel(0.4)
    waited, low, high = _stop_time(board, watch)
    measure("last rosbridge /cmd_vel -> motors stopped", waited,
            CMD_VEL_TIMEOUT_MS, "ms", high - CMD_VEL_TIMEOUT_MS)
    assert low <= waited <= high


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@needs_duty
def test_rosbridge_socket_drop_stops_the_robot(board: Any, bridge: Bridge) -> None:
    watch = bridge.cmd_vel(0.4)
    bridge.ws.socket.close()  # the browser tab dies: no close handshake
    waited, low, high = _stop_time(board, watch)
    assert low <= waited <= high


@pytest.mark.req("SAFE-ESTOP")
@pytest.mark.needs("estop_actuator")
def test_estop_state_changes_reach_a_rosbridge_subscriber(board: Any, bridge: Bridge) -> None:
    bridge.send(op="subscribe", id="estop", topic="/emergency_stop_state")
    first = bridge.take("publish", "E-stop state sample", topic="/emergency_stop_state")
    assert first["msg"] == {"data": False}
    board.actions.estop_press()
    try:
        bridge.until(lambda: any(m.get("msg") == {"data": True} for m in bridge.inbox),
                     "no E-stop state true after the button press")
    finally:
        board.actions.estop_release()
    board.wait(100)  # the button's debounce sees it up
    bridge.inbox.clear()
    # the release armed the recovery: the confirm over rosbridge completes it, and the
    # subscriber sees the state clear
    assert bridge.call("/safety/confirm_reset")["values"]["success"] is True
    bridge.until(lambda: any(m.get("msg") == {"data": False} for m in bridge.inbox),
                 "no E-stop state false after the recovery")


@needs_duty
def test_with_auth_on_nothing_moves_before_a_valid_mac(board: Any) -> None:
    for b, _ in _companion(board, auth_secret=SECRET):
        b.send(op="publish", id="early", topic="/cmd_vel", msg={"linear": {"x": 0.4}})
        refused = b.take("status", "refusal of the unauthenticated publish", id="early")
        assert "authenticate first" in refused["msg"]
        board.wait(50)
        assert drive(board) == 0
        now = int(time.time())
        mac = auth_mac(SECRET, "client", "companion", "r1", now, "user", now + 60)
        b.send(op="auth", mac=mac, client="client", dest="companion", rand="r1", t=now,
               level="user", end=now + 60)
        b.wait_graph()
        b.cmd_vel(0.4)
        assert applied_drive(board) > 0
