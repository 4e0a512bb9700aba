"""DTLS and plaintext commands into the real Firmware on the simulated board, through the
FirmwareControlTarget adapter: the safety rules hold whatever channel a command comes in on."""

from __future__ import annotations

import math

import pytest
from net_fakes import OPERATOR_ID, ROBOT_ID, MemoryClient, make_store

from firmware_ref.hal import ms
from firmware_ref.net import control_proto as cp
from firmware_ref.net.control_interface import ControlTarget
from firmware_ref.net.firmware_adapter import FirmwareControlTarget
from firmware_ref.net.stack import NetConfig, NetStack
from firmware_ref.safety import SafetyState
from rig.sim.runner import SimRunner

WHEEL_RADIUS_M = 0.030


class Robot:
    def __init__(self, allow_plaintext: bool = False) -> None:
        self.runner = SimRunner()
        self.runner.boot()
        self.runner.run_until_us(ms(100))
        assert self.runner.firmware.core.state is SafetyState.SAFETY_NORMAL
        self.store = make_store()
        self.target = FirmwareControlTarget(self.runner.firmware)
        self.net = NetStack(
            self.runner.clock,
            self.target,
            self.store,
            NetConfig(allow_plaintext_ctrl=allow_plaintext),
        )
        assert self.net.dtls is not None
        self._port = 45000

    def client(self, identity: str = ROBOT_ID) -> MemoryClient:
        assert self.net.dtls is not None
        self._port += 1
        c = MemoryClient(self.net.dtls, identity, self.store[identity], ("127.0.0.1", self._port))
        c.handshake()
        return c

    def drive(self, client: MemoryClient, vx: float, vy: float, wz: float, for_ms: int) -> None:
        for _ in range(for_ms // 100):
            client.velocity(vx, vy, wz)
            self.runner.run_for_ms(100)

    def max_rim_mps(self) -> float:
        return max(abs(w) for w in self.runner.board.wheel_speeds_radps()) * WHEEL_RADIUS_M

    def moving(self) -> bool:
        return any(d != 0.0 for d in self.runner.board.motor_drive_duties())


def test_the_adapter_is_a_control_target() -> None:
    robot = Robot()
    assert isinstance(robot.target, ControlTarget)


@pytest.mark.req("SAFE-CLAMP")
@pytest.mark.req("NET-DTLS")
def test_dtls_velocity_is_clamped_on_the_wheels() -> None:
    robot = Robot()
    c = robot.client()
    assert c.velocity(3.0).result is cp.ResultCode.CLAMPED
    robot.drive(c, 3.0, 0.0, 0.0, 800)
    assert robot.max_rim_mps() <= 1.0 * 1.02
    assert robot.max_rim_mps() > 0.8


@pytest.mark.req("SAFE-ESTOP")
def test_dtls_commands_cannot_move_an_estopped_robot() -> None:
    robot = Robot()
    c = robot.client()
    robot.runner.board.press_button()
    robot.runner.run_for_ms(200)
    assert robot.runner.firmware.core.state is SafetyState.SAFETY_ESTOPPED
    r = c.velocity(0.5)
    assert r.result is cp.ResultCode.ESTOPPED
    assert r.state is cp.WireSafetyState.SAFETY_ESTOPPED
    robot.drive(c, 0.5, 0.0, 0.0, 300)
    assert not robot.moving()
    assert c.request(cp.RecoveryConfirm(c.next_seq())).result is cp.ResultCode.NOT_PENDING


@pytest.mark.req("SAFE-RECOVERY")
def test_recovery_confirm_over_dtls_from_the_holder() -> None:
    robot = Robot()
    holder, other = robot.client(), robot.client(OPERATOR_ID)
    holder.velocity(0.0)
    fw = robot.runner.firmware
    robot.runner.board.press_button()
    robot.runner.run_for_ms(200)
    robot.runner.board.release_button()
    robot.runner.run_for_ms(200)
    assert fw.core.state is SafetyState.SAFETY_RECOVERY_PENDING
    assert other.request(cp.RecoveryConfirm(other.next_seq())).result is (
        cp.ResultCode.NOT_AUTHORITY
    )
    r = holder.request(cp.RecoveryConfirm(holder.next_seq()))
    assert r.result is cp.ResultCode.ACCEPTED
    assert r.state is cp.WireSafetyState.SAFETY_NORMAL


@pytest.mark.req("SAFE-RECOVERY")
def test_after_a_soft_stop_the_holder_recovers_with_reset_then_confirm() -> None:
    robot = Robot()
    holder, other = robot.client(), robot.client(OPERATOR_ID)
    robot.drive(holder, 0.3, 0.0, 0.0, 300)
    assert holder.request(cp.SoftStop(holder.next_seq())).result is cp.ResultCode.ACCEPTED
    robot.runner.run_for_ms(20)
    fw = robot.runner.firmware
    assert fw.core.state is SafetyState.SAFETY_ESTOPPED
    assert not robot.moving()
    # no button release will start recovery here: the request is the operator's safety_reset()
    assert other.request(cp.RecoveryRequest(other.next_seq())).result is (
        cp.ResultCode.NOT_AUTHORITY
    )
    assert fw.core.state is SafetyState.SAFETY_ESTOPPED
    r = holder.request(cp.RecoveryRequest(holder.next_seq()))
    assert r.result is cp.ResultCode.ACCEPTED
    assert r.state is cp.WireSafetyState.SAFETY_RECOVERY_PENDING
    robot.runner.run_for_ms(100)
    assert not robot.moving()
    r = holder.request(cp.RecoveryConfirm(holder.next_seq()))
    assert r.result is cp.ResultCode.ACCEPTED
    assert r.state is cp.WireSafetyState.SAFETY_NORMAL
    robot.drive(holder, 0.3, 0.0, 0.0, 300)
    assert robot.moving()


@pytest.mark.req("SAFE-RECOVERY")
def test_reset_request_is_refused_while_the_button_is_held() -> None:
    robot = Robot()
    c = robot.client()
    c.velocity(0.0)
    robot.runner.board.press_button()
    robot.runner.run_for_ms(200)
    r = c.request(cp.RecoveryRequest(c.next_seq()))
    assert r.result is cp.ResultCode.ESTOPPED
    assert robot.runner.firmware.core.state is SafetyState.SAFETY_ESTOPPED


@pytest.mark.req("SAFE-CLAMP")
def test_speed_limit_over_dtls_is_applied_and_the_cap_refused() -> None:
    robot = Robot()
    c = robot.client(OPERATOR_ID)
    r = c.request(cp.SetSpeedLimit(c.next_seq(), 0.5))
    assert r.result is cp.ResultCode.ACCEPTED
    assert r.speed_limit_mps == pytest.approx(0.5)
    assert c.request(cp.SetSpeedLimit(c.next_seq(), 1.5)).result is (
        cp.ResultCode.REFUSED_ABOVE_CAP
    )
    assert c.request(cp.SetSpeedLimit(c.next_seq(), float("nan"))).result is (
        cp.ResultCode.INVALID_VALUE
    )
    assert robot.runner.firmware.safety_get_speed_limit() == pytest.approx(0.5)
    robot.drive(c, 2.0, 0.0, 0.0, 800)
    assert robot.max_rim_mps() <= 0.5 * 1.02


@pytest.mark.req("SAFE-CLAMP")
def test_non_finite_velocity_over_dtls_stops() -> None:
    robot = Robot()
    c = robot.client()
    robot.drive(c, 0.4, 0.0, 0.0, 300)
    assert robot.moving()
    assert c.velocity(math.inf).result is cp.ResultCode.INVALID_VALUE
    robot.runner.run_for_ms(50)
    assert not robot.moving()


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
def test_soft_stop_over_dtls_from_a_non_holder_stops_the_motors() -> None:
    robot = Robot()
    holder, other = robot.client(), robot.client(OPERATOR_ID)
    robot.drive(holder, 0.4, 0.0, 0.0, 300)
    assert robot.moving()
    assert other.request(cp.SoftStop(other.next_seq())).result is cp.ResultCode.ACCEPTED
    robot.runner.run_for_ms(20)
    assert not robot.moving()


@pytest.mark.req("NET-UDP")
@pytest.mark.req("SAFE-CLAMP")
def test_plaintext_with_the_option_is_clamped_on_the_wheels() -> None:
    robot = Robot(allow_plaintext=True)
    peer = ("127.0.0.1", 50000)
    for seq in range(1, 9):
        (out,) = robot.net.command_datagram(peer, cp.encode(cp.Velocity(seq, 0.0, 2.0, 0.0)))
        reply = cp.decode(out[1])
        assert isinstance(reply, cp.Reply) and reply.result is cp.ResultCode.CLAMPED
        robot.runner.run_for_ms(100)
    assert robot.max_rim_mps() <= 1.0 * 1.02


@pytest.mark.req("NET-UDP")
def test_plaintext_without_the_option_moves_nothing() -> None:
    robot = Robot()
    for seq in range(1, 6):
        assert (
            robot.net.command_datagram(("127.0.0.1", 1), cp.encode(cp.Velocity(seq, 1, 0, 0))) == []
        )
        robot.runner.run_for_ms(100)
    assert not robot.moving()
    assert robot.runner.firmware.status().safety.counters.cmd_accepted == 0


def test_telemetry_reports_the_firmware_state() -> None:
    robot = Robot()
    c = robot.client()
    robot.drive(c, 0.3, 0.0, 0.0, 500)
    t = cp.decode(robot.net.telemetry_payload(1))
    assert isinstance(t, cp.Telemetry)
    assert t.state is cp.WireSafetyState.SAFETY_NORMAL
    assert t.authority_holder == ROBOT_ID
    assert any(d > 0 for d in t.motor_duty)
    assert any(w > 0 for w in t.wheel_radps)
    assert t.cmds_accepted >= 5
    assert t.control_ticks > 50
    assert t.bus_voltage_v > 7.0
    assert t.last_cmd_age_ms < 200
