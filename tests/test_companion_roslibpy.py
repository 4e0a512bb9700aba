"""roslibpy, a real rosbridge client, against a real ``rig emulate --port-base 0 --companion``
process (real clock): the board's topics, /ultrasonic/front samples, a service call, a
3 m/s /cmd_vel clamped at the motors, the stop within the cmd_vel timeout once it stops
publishing, and a reconnect."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from emulators import emulator_process

from rig.emulator.bench_api import BenchClient
from rig.pytest_plugin.links import motor_drive

roslibpy = pytest.importorskip("roslibpy", reason="roslibpy is in the dev extra")

pytestmark = pytest.mark.slow
DEADLINE_S = 30.0
FULL_DUTY_RIM_MPS = 1.35  # docs/safety.md
CMD_COUNTERS = ("cmd_accepted", "cmd_clamped", "cmd_refused", "cmd_invalid")
BOARD_SERVICES = {"/safety/confirm_reset", "/safety/reset", "/safety/set_speed_limit",
                  "/safety/get_speed_limit"}  # docs/uros.md


def until(done: Callable[[], Any], what: str, timeout_s: float = DEADLINE_S) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        got = done()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} within {timeout_s:g} s")
        time.sleep(0.01)


@pytest.fixture(scope="module")
def emulator(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("companion")
    with emulator_process(tmp, "--companion") as ready:
        yield ready


def connect(url: str) -> Any:
    assert url.startswith("ws://")
    host, port = url.removeprefix("ws://").rsplit(":", 1)
    ros = roslibpy.Ros(host=host, port=int(port))
    ros.run(timeout=DEADLINE_S)
    return ros


@pytest.fixture
def ros(emulator: dict[str, Any]) -> Iterator[Any]:
    client = connect(emulator["rosbridge"])
    # the node creates its entities one after another (topics first, repliers last): a
    # test starts once the whole graph is on the companion, not at its first topic
    until(lambda: "/cmd_vel" in client.get_topics()
          and set(client.get_services()) >= BOARD_SERVICES,
          "the board's whole graph (topics and services) on the companion")
    try:
        yield client
    finally:
        client.close()


def test_ready_line_names_the_rosbridge_url(emulator: dict[str, Any]) -> None:
    assert emulator["rosbridge"].startswith("ws://127.0.0.1:")
    assert not emulator["rosbridge"].endswith(":0")


def test_roslibpy_lists_the_boards_graph_and_receives_the_range(ros: Any) -> None:
    topics = ros.get_topics()
    for name in ("/cmd_vel", "/ultrasonic/front", "/imu/data", "/odom",
                 "/emergency_stop_state", "/safety_state"):
        assert name in topics
    assert ros.get_topic_type("/ultrasonic/front") == "sensor_msgs/msg/Range"
    assert "/safety/get_speed_limit" in ros.get_services()
    assert "/esp32_node" in ros.get_nodes()
    got: list[dict[str, Any]] = []
    topic = roslibpy.Topic(ros, "/ultrasonic/front", "sensor_msgs/msg/Range")
    topic.subscribe(got.append)
    until(lambda: len(got) >= 3, "three /ultrasonic/front samples")
    topic.unsubscribe()
    sample = got[0]
    assert sample["header"]["frame_id"] == "ultrasonic_front"
    assert set(sample["header"]["stamp"]) == {"sec", "nanosec"}
    assert sample["radiation_type"] == 0
    assert sample["range"] is None or 0.02 <= sample["range"] <= 4.0  # +inf arrives as null


def test_roslibpy_service_call(ros: Any) -> None:
    service = roslibpy.Service(ros, "/safety/get_speed_limit",
                               "robot_interfaces/srv/GetSpeedLimit")
    reply = service.call(roslibpy.ServiceRequest({}), timeout=DEADLINE_S)
    assert reply["limit_mps"] == pytest.approx(1.0)
    assert reply["hard_cap_mps"] == pytest.approx(1.2)


def test_roslibpy_cmd_vel_is_clamped_and_stops_within_the_timeout(
    emulator: dict[str, Any], ros: Any
) -> None:
    cmd_vel = roslibpy.Topic(ros, "/cmd_vel", "geometry_msgs/msg/Twist")
    with BenchClient(emulator["control"]) as bench:

        def truth() -> dict[str, Any]:
            gt: dict[str, Any] = bench.call("ground_truth")
            return gt

        def taken(gt: dict[str, Any]) -> int:
            return sum(int(gt["safety"]["counters"][k]) for k in CMD_COUNTERS)

        start = taken(truth())
        twist = roslibpy.Message({"linear": {"x": 3.0, "y": 0.0, "z": 0.0},
                                  "angular": {"x": 0.0, "y": 0.0, "z": 0.0}})
        # publish at 20 Hz until the motors run, then for a little longer
        deadline = time.monotonic() + DEADLINE_S
        while motor_drive(truth()) == 0:
            assert time.monotonic() < deadline, "a rosbridge /cmd_vel never drove the motors"
            cmd_vel.publish(twist)
            time.sleep(0.05)
        for _ in range(5):
            cmd_vel.publish(twist)
            time.sleep(0.05)
        gt = truth()
        assert taken(gt) > start
        assert gt["safety"]["state"] == "SAFETY_NORMAL"
        assert motor_drive(gt) * FULL_DUTY_RIM_MPS == pytest.approx(1.0, abs=0.005)
        # it publishes once more and stops: the last command the board takes is taken
        # after this poll; each later poll brackets it, and the stop, in board time
        gt = truth()
        last, prev_poll = taken(gt), int(gt["now_us"])
        cmd_vel.publish(twist)
        before_take = after_take = running_at = prev_poll
        while True:
            gt = truth()
            now = int(gt["now_us"])
            if taken(gt) != last:
                last, before_take, after_take = taken(gt), prev_poll, now
            if motor_drive(gt) == 0:
                stopped_at = now
                break
            running_at = prev_poll = now
            assert now - after_take < 5_000_000, "motors still running 5 s later"
        # the firmware stops 500..510 ms after the last command it took (docs/safety.md)
        assert (running_at - after_take) / 1000 < 510
        assert (stopped_at - before_take) / 1000 >= 490


def test_roslibpy_reconnects(emulator: dict[str, Any], ros: Any) -> None:
    ros.close()
    again = connect(emulator["rosbridge"])
    try:
        assert "/cmd_vel" in again.get_topics()
    finally:
        again.close()
