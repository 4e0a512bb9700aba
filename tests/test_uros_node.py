"""The firmware's micro-ROS node against the XRCE Agent core on one stepped clock: graph and
names, publish rates, /cmd_vel to the motors with the safety rules, services, reconnection."""

from __future__ import annotations

import pytest
from uros_harness import UrosBench, call, cmd_vel, make_uros_bench

from firmware_ref.motion.mecanum import wheel_rim_speed_mps
from firmware_ref.safety.state import SafetyState
from firmware_ref.settings import DEFAULT_SPEED_LIMIT_MPS, HARD_SPEED_CAP_MPS
from firmware_ref.uros.node import (
    SERVICE_CONFIRM_RESET,
    SERVICE_GET_SPEED_LIMIT,
    SERVICE_RESET,
    SERVICE_SET_SPEED_LIMIT,
    TOPIC_SAFETY_STATE,
    UrosConfig,
)
from firmware_ref.uros.transport import BufferUart
from firmware_ref.xrce.messages import (
    OBJK_DATAWRITER,
    OBJK_PARTICIPANT,
    QOS_RELIABLE,
    DataWriterBinary,
    ParticipantBinary,
    ServiceBinary,
)
from firmware_ref.xrce.session import SessionLost, split_sample_identity
from firmware_ref.xrce.types import GET_SPEED_LIMIT, SET_SPEED_LIMIT, TRIGGER
from rig.uros.xrce_agent import DataWritten

S = SafetyState


def ready_bench(**kwargs: object) -> UrosBench:
    bench = make_uros_bench(**kwargs)  # type: ignore[arg-type]
    assert bench.run_until(
        lambda: bench.node.ready and bench.node.firmware.core.state is S.SAFETY_NORMAL, 3_000
    ), bench.node.stats
    return bench


def max_duty(bench: UrosBench) -> float:
    return max(abs(d) for d in bench.runner.board.motor_drive_duties())


EXPECTED_TOPICS = {
    "rt/ultrasonic/front": "sensor_msgs::msg::dds_::Range_",
    "rt/imu/data": "sensor_msgs::msg::dds_::Imu_",
    "rt/odom": "nav_msgs::msg::dds_::Odometry_",
    "rt/emergency_stop_state": "std_msgs::msg::dds_::Bool_",
    "rt/safety_state": "std_msgs::msg::dds_::String_",
    "rt/cmd_vel": "geometry_msgs::msg::dds_::Twist_",
}


@pytest.mark.req("NET-UROS")
def test_graph_has_ros_names_types_and_the_node_name() -> None:
    bench = ready_bench()
    graph = bench.agent.topic_graph()
    assert {name: info.type_name for name, info in graph.items()} == EXPECTED_TOPICS
    assert graph["rt/cmd_vel"].readers and not graph["rt/cmd_vel"].writers
    assert all(len(graph[t].writers) == 1 for t in EXPECTED_TOPICS if t != "rt/cmd_vel")
    (session,) = bench.agent.sessions.values()
    participant = next(e for e in session.entities.values() if e.object_id.kind == OBJK_PARTICIPANT)
    assert isinstance(participant.binary, ParticipantBinary)
    assert participant.binary.name == "esp32_node"
    services = {
        e.topic_name: e.binary for e in session.entities.values() if e.object_id.kind == 0x08
    }
    assert set(services) == {
        SERVICE_CONFIRM_RESET,
        SERVICE_RESET,
        SERVICE_SET_SPEED_LIMIT,
        SERVICE_GET_SPEED_LIMIT,
    }
    confirm = services[SERVICE_CONFIRM_RESET]
    assert isinstance(confirm, ServiceBinary)
    assert confirm.request_topic_name == "rq/safety/confirm_resetRequest"
    assert confirm.reply_topic_name == "rr/safety/confirm_resetReply"
    assert confirm.request_type == "std_srvs::srv::dds_::Trigger_Request_"
    # sensors best effort (sensor-data QoS); odometry and safety state reliable
    reliable = {}
    for ent in session.entities.values():
        if ent.object_id.kind == OBJK_DATAWRITER:
            assert isinstance(ent.binary, DataWriterBinary)
            assert ent.binary.qos is not None
            reliable[ent.topic_name] = bool(ent.binary.qos.flags & QOS_RELIABLE)
    assert reliable == {
        "rt/ultrasonic/front": False,
        "rt/imu/data": False,
        "rt/odom": True,
        "rt/emergency_stop_state": True,
        "rt/safety_state": True,
    }


@pytest.mark.req("NET-UROS")
def test_every_topic_publishes_at_its_documented_rate() -> None:
    bench = ready_bench()
    bench.runner.board.set_obstacle_distance(1.5)
    bench.run_ms(1_000)  # the IMU finishes its init in here
    start = len(bench.events)
    bench.run_ms(2_000)
    bench.events = bench.events[start:]
    counts = {
        t: len(bench.samples(t))
        for t in ("/ultrasonic/front", "/imu/data", "/odom", "/emergency_stop_state")
    }
    assert 19 <= counts["/ultrasonic/front"] <= 21  # 10 Hz
    assert 99 <= counts["/imu/data"] <= 101  # 50 Hz
    assert 19 <= counts["/odom"] <= 21  # 10 Hz
    assert 2 <= counts["/emergency_stop_state"] <= 3  # 1 Hz keep-alive
    rng = bench.samples("/ultrasonic/front")[-1]
    assert rng["range"] == pytest.approx(1.5, abs=0.02)
    assert rng["radiation_type"] == 0 and rng["max_range"] == 4.0
    assert bench.samples("/safety_state")[-1] == {"data": "SAFETY_NORMAL"}
    imu = bench.samples("/imu/data")[-1]
    assert imu["header"] == {"stamp": imu["header"]["stamp"], "frame_id": "imu_link"}  # type: ignore[index]


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
def test_cmd_vel_drives_the_motors_and_500_ms_of_silence_stops_them() -> None:
    bench = ready_bench()
    for _ in range(10):
        bench.run_ms(100)
        assert cmd_vel(bench, vx=0.5) == 1
        last = bench.now_us
    bench.run_ms(10)
    assert max_duty(bench) > 0.2
    assert bench.node.stats.cmd_vel_received == 10
    bench.run_until(lambda: max_duty(bench) == 0.0, 1_000)
    stopped_after_ms = (bench.now_us - last) / 1000
    assert 480 <= stopped_after_ms <= 530, stopped_after_ms
    # the robot drove forward: odometry says so
    odom = bench.samples("/odom")[-1]
    assert odom["pose"]["pose"]["position"]["x"] > 0.1  # type: ignore[index]


def drive_for(bench: UrosBench, vx: float, ms: int) -> None:
    for _ in range(ms // 50):
        cmd_vel(bench, vx=vx)
        bench.run_ms(50)


def max_rim_speed_mps(bench: UrosBench) -> float:
    return max(abs(wheel_rim_speed_mps(w)) for w in bench.runner.board.wheel_speeds_radps())


@pytest.mark.req("SAFE-CLAMP")
def test_cmd_vel_over_the_limit_is_clamped_as_on_dtls() -> None:
    bench = ready_bench()
    fw = bench.node.firmware
    drive_for(bench, 5.0, 1_500)
    assert fw.core.counters.cmd_clamped > 0
    assert max_rim_speed_mps(bench) <= fw.safety_get_speed_limit() * 1.05
    assert max_rim_speed_mps(bench) > 0.5 * fw.safety_get_speed_limit()
    # a lower limit set over the service applies to the commands that follow
    reply = call(bench, SERVICE_SET_SPEED_LIMIT, SET_SPEED_LIMIT, {"limit_mps": 0.4}, 500)
    assert reply is not None and reply["success"] is True
    drive_for(bench, 5.0, 1_500)
    assert max_rim_speed_mps(bench) <= 0.4 * 1.05


@pytest.mark.req("SAFE-CLAMP")
def test_speed_limit_services_refuse_above_the_hard_cap() -> None:
    bench = ready_bench()
    reply = call(bench, SERVICE_SET_SPEED_LIMIT, SET_SPEED_LIMIT, {"limit_mps": 2.0}, 500)
    assert reply is not None and reply["success"] is False
    assert f"{HARD_SPEED_CAP_MPS} m/s hard cap" in str(reply["message"])
    got = call(bench, SERVICE_GET_SPEED_LIMIT, GET_SPEED_LIMIT, {}, 500)
    assert got == {"limit_mps": DEFAULT_SPEED_LIMIT_MPS, "hard_cap_mps": HARD_SPEED_CAP_MPS}
    assert call(bench, SERVICE_SET_SPEED_LIMIT, SET_SPEED_LIMIT, {"limit_mps": 0.8}, 500) == {
        "success": True,
        "message": "speed limit 0.8 m/s",
    }
    got = call(bench, SERVICE_GET_SPEED_LIMIT, GET_SPEED_LIMIT, {}, 500)
    assert got is not None and got["limit_mps"] == pytest.approx(0.8)


@pytest.mark.req("SAFE-ESTOP")
@pytest.mark.req("SAFE-RECOVERY")
def test_estop_is_published_refuses_cmd_vel_and_recovers_only_by_the_confirm_service() -> None:
    bench = ready_bench()
    cmd_vel(bench, vx=0.5)
    bench.run_ms(50)
    assert max_duty(bench) > 0
    bench.runner.board.press_button()
    bench.run_ms(100)
    assert max_duty(bench) == 0.0
    assert bench.samples("/emergency_stop_state")[-1] == {"data": True}
    assert bench.samples("/safety_state")[-1] == {"data": "SAFETY_ESTOPPED"}
    # no software path re-enables the motors while the button is pressed
    for _ in range(5):
        cmd_vel(bench, vx=0.5)
        bench.run_ms(20)
        assert max_duty(bench) == 0.0
    assert bench.node.stats.cmd_vel_refused >= 5
    pressed = call(bench, SERVICE_CONFIRM_RESET, TRIGGER, {}, 500)
    assert pressed is not None and pressed["success"] is False
    bench.runner.board.release_button()
    bench.run_ms(100)
    assert bench.samples("/safety_state")[-1] == {"data": "SAFETY_RECOVERY_PENDING"}
    assert bench.samples("/emergency_stop_state")[-1] == {"data": True}
    cmd_vel(bench, vx=0.5)
    bench.run_ms(20)
    assert max_duty(bench) == 0.0  # still stopped while recovery is pending
    confirmed = call(bench, SERVICE_CONFIRM_RESET, TRIGGER, {}, 500)
    assert confirmed == {"success": True, "message": "accepted"}
    bench.run_ms(30)
    assert bench.samples("/emergency_stop_state")[-1] == {"data": False}
    assert bench.samples("/safety_state")[-1] == {"data": "SAFETY_NORMAL"}
    cmd_vel(bench, vx=0.5)
    bench.run_ms(20)
    assert max_duty(bench) > 0


@pytest.mark.req("SAFE-RECOVERY")
def test_reset_service_is_refused_in_normal_and_reports_why() -> None:
    bench = ready_bench()
    reply = call(bench, SERVICE_RESET, TRIGGER, {}, 500)
    assert reply is not None and reply["success"] is False
    assert str(reply["message"]).startswith("refused")


def _replies(bench: UrosBench, service: str, seq: int) -> list[bytes]:
    return [
        split_sample_identity(e.data)[1]
        for e in bench.events
        if isinstance(e, DataWritten)
        and e.topic_name == service
        and split_sample_identity(e.data)[0] == seq
    ]


@pytest.mark.req("NET-UROS")
@pytest.mark.req("SAFE-CLAMP")
def test_a_reply_behind_a_full_reliable_history_waits_for_room_and_is_not_lost() -> None:
    """The suites' "first reply missing" bug: an agent not pumped between exchanges leaves
    the node's state samples unacknowledged, the 4-slot history of stream 0x80 fills, and
    the reply to the next request was dropped although the request had been carried out."""
    # state keep-alives every 200 ms fill the history quickly, before the node's 2 s
    # silence timeout would give up the session
    bench = ready_bench(uros_config=UrosConfig(state_period_us=200_000))
    assert call(bench, SERVICE_GET_SPEED_LIMIT, GET_SPEED_LIMIT, {}, 500) is not None
    bench.hold_uplink = True
    state_pub = bench.node.publishers[TOPIC_SAFETY_STATE]
    # a state sample found no slot: stream 0x80's history is full of unacknowledged samples
    assert bench.run_until(lambda: state_pub.pending is not None, 1_500)
    seq = bench.agent.call_service(
        SERVICE_SET_SPEED_LIMIT, SET_SPEED_LIMIT.request.encode({"limit_mps": 0.7}), bench.now_us
    )
    assert seq is not None
    bench.run_ms(10)
    assert bench.node.firmware.safety_get_speed_limit() == pytest.approx(0.7)  # carried out
    bench.hold_uplink = False
    assert bench.run_until(lambda: _replies(bench, SERVICE_SET_SPEED_LIMIT, seq), 500)
    (reply,) = _replies(bench, SERVICE_SET_SPEED_LIMIT, seq)
    assert SET_SPEED_LIMIT.response.decode(reply) == {
        "success": True,
        "message": "speed limit 0.7 m/s",
    }
    # and the next service's first reply comes at once, as the suites call them
    got = call(bench, SERVICE_GET_SPEED_LIMIT, GET_SPEED_LIMIT, {}, 500)
    assert got is not None and got["limit_mps"] == pytest.approx(0.7)



@pytest.mark.req("NET-UROS")
def test_node_re_establishes_and_recreates_its_entities_after_an_agent_restart() -> None:
    bench = ready_bench()
    bench.restart_agent()
    lost_at = bench.now_us
    assert bench.run_until(lambda: len(bench.agent.topic_graph()) == 6, 3_000)
    bench.run_until(lambda: bench.node.ready, 1_000)
    recovered_ms = (bench.now_us - lost_at) / 1000
    assert recovered_ms < 600, recovered_ms  # a ping after 200 ms of silence finds out
    assert bench.node.stats.sessions == 2 and bench.node.stats.sessions_lost == 1
    bench.run_ms(20)  # the READ_DATA for /cmd_vel follows the last CREATE
    assert cmd_vel(bench, vx=0.3) == 1
    bench.run_ms(20)
    assert max_duty(bench) > 0


@pytest.mark.req("NET-UROS")
def test_agent_takes_the_rebooted_board_s_new_session_and_drops_the_old_one() -> None:
    bench = ready_bench()
    old_key = next(iter(bench.agent.sessions.values())).key
    bench.reboot_board()
    assert bench.run_until(
        lambda: bench.node.ready and bench.node.firmware.core.state is S.SAFETY_NORMAL, 3_000
    )
    lost = [e for e in bench.events if isinstance(e, SessionLost)]
    assert lost and lost[-1].peer == old_key
    (session,) = bench.agent.sessions.values()
    assert session.key != old_key
    graph = bench.agent.topic_graph()
    assert all(len(info.writers) + len(info.readers) == 1 for info in graph.values())
    assert cmd_vel(bench, vx=0.3) == 1
    bench.run_ms(20)
    assert max_duty(bench) > 0


@pytest.mark.req("NET-UROS")
def test_node_keeps_trying_while_no_agent_listens_then_logs_in() -> None:
    bench = make_uros_bench()
    bench.agent_alive = False
    bench.run_ms(15_000)  # ten CREATE_CLIENTs, give up, start over
    assert not bench.node.ready
    bench.agent_alive = True
    assert bench.run_until(lambda: bench.node.ready, 2_000)


def test_malformed_cmd_vel_is_counted_not_applied() -> None:
    bench = ready_bench()
    assert bench.agent.publish("rt/cmd_vel", b"\x01\x02\x03", bench.now_us) == 1
    bench.run_ms(20)
    assert bench.node.stats.bad_samples == 1
    assert max_duty(bench) == 0.0


def test_node_stops_with_the_firmware_power() -> None:
    bench = ready_bench()
    bench.node.firmware.shutdown()
    bench.run_ms(20)
    assert not bench.node.running
    bench.uart.take()
    bench.run_ms(500)
    assert bench.uart.take() == b""


def test_config_rejects_non_positive_periods() -> None:
    with pytest.raises(ValueError, match="imu_period_us"):
        UrosConfig(imu_period_us=0)


@pytest.mark.req("NET-UROS")
def test_telemetry_asked_beyond_the_wire_is_skipped_not_queued_ahead_of_safety_state() -> None:
    bench = ready_bench(uros_config=UrosConfig(poll_period_us=1_000, imu_period_us=1_000))
    bench.run_ms(1_000)  # IMU init
    written = bench.node.session.stats.bytes_out
    start = len(bench.events)
    bench.run_ms(2_000)
    bench.events = bench.events[start:]
    wire_bytes_per_s = bench.node.firmware.config.uart_baud / 10
    sent_per_s = (bench.node.session.stats.bytes_out - written) / 2
    assert sent_per_s <= wire_bytes_per_s * 1.02  # never more than the UART can carry
    assert bench.node.stats.tx_full_skips > 500  # 1 kHz of 331-byte samples does not fit
    assert 200 <= len(bench.samples("/imu/data")) <= 2 * 280  # what fits: about 278 a second
    assert len(bench.samples("/emergency_stop_state")) >= 2  # the 1 Hz keep-alive holds
    assert len(bench.samples("/odom")) >= 18


class _BackedUpUart(BufferUart):
    """A UART whose driver reports its TX buffer full (the wire slower than the baud)."""

    backlog = 0

    def tx_pending(self) -> int | None:
        return self.backlog


def test_a_full_tx_buffer_reported_by_the_driver_skips_sensors_but_not_safety_state() -> None:
    bench = ready_bench()
    uart = _BackedUpUart()
    bench.node.uart = uart
    bench.uart = uart
    bench.run_ms(1_000)
    start = len(bench.events)
    uart.backlog = 4_096
    bench.run_ms(2_000)
    bench.events = bench.events[start:]
    assert bench.samples("/ultrasonic/front") == [] and bench.samples("/imu/data") == []
    assert len(bench.samples("/emergency_stop_state")) >= 2
    assert len(bench.samples("/odom")) >= 18
    uart.backlog = 0
    bench.run_ms(500)
    assert bench.samples("/ultrasonic/front")
