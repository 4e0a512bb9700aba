"""The micro-ROS link under 1 % byte errors (one flipped bit in 1 % of the bytes, both ways):
the reliable streams recover, the node comes up, and every safety rule still holds."""

from __future__ import annotations

import pytest
from uros_harness import UrosBench, call, cmd_vel, make_uros_bench

from firmware_ref.motion.mecanum import wheel_rim_speed_mps
from firmware_ref.safety.state import SafetyState
from firmware_ref.uros.node import SERVICE_CONFIRM_RESET
from firmware_ref.xrce.types import TRIGGER

S = SafetyState
BYTE_ERROR_RATE = 0.01  # = a bit error rate of 0.125 %; docs/uros.md says why not 1 % of bits


def noisy_bench(seed: int) -> UrosBench:
    bench = make_uros_bench(seed=seed, bit_error_rate=BYTE_ERROR_RATE)
    assert bench.run_until(
        lambda: bench.node.ready and bench.node.firmware.core.state is S.SAFETY_NORMAL, 40_000
    ), bench.node.stats
    bench.run_ms(100)
    return bench


def duty(bench: UrosBench) -> float:
    return max(abs(d) for d in bench.runner.board.motor_drive_duties())


@pytest.mark.slow
@pytest.mark.req("NET-UROS")
@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@pytest.mark.req("SAFE-CLAMP")
@pytest.mark.parametrize("seed", [1, 2])
def test_noisy_link_drives_clamps_and_times_out_safely(seed: int) -> None:
    bench = noisy_bench(seed)
    fw = bench.node.firmware
    limit = fw.safety_get_speed_limit()
    running = 0
    for _ in range(30):
        cmd_vel(bench, vx=3.0)  # above the limit: clamped whatever the link does
        for _ in range(10):
            bench.run_ms(10)
            rims = [abs(wheel_rim_speed_mps(w)) for w in bench.runner.board.wheel_speeds_radps()]
            assert max(rims) <= limit * 1.05
        running += duty(bench) > 0
    assert running >= 20, running  # most commands got through and moved the robot
    # both ends saw damage and repaired it
    assert bench.node.session.counters()["crc_errors"] > 0
    assert bench.agent.counters()["crc_errors"] > 0
    assert bench.agent.counters()["retransmissions"] > 0
    # silence: the motors stop 500 ms after the last /cmd_vel that actually arrived
    bench.run_until(lambda: duty(bench) == 0.0, 3_000)
    last = fw.core.status().last_command
    assert last is not None
    assert bench.now_us - last.t_us <= 515_000


@pytest.mark.slow
@pytest.mark.req("SAFE-ESTOP")
@pytest.mark.req("SAFE-RECOVERY")
def test_noisy_link_reports_estop_and_recovers_only_by_confirm() -> None:
    bench = noisy_bench(3)
    cmd_vel(bench, vx=0.5)
    bench.run_until(lambda: duty(bench) > 0, 2_000)
    bench.runner.board.press_button()
    bench.run_ms(60)  # debounce: motors stop locally, whatever the link does
    assert duty(bench) == 0.0
    assert bench.run_until(
        lambda: bench.samples("/emergency_stop_state")[-1:] == [{"data": True}], 3_000
    )
    for _ in range(10):
        cmd_vel(bench, vx=0.5)
        bench.run_ms(50)
        assert duty(bench) == 0.0
    bench.runner.board.release_button()
    bench.run_ms(100)
    assert duty(bench) == 0.0
    reply = None
    for _ in range(3):  # a reply can be late; the request itself is reliable
        reply = call(bench, SERVICE_CONFIRM_RESET, TRIGGER, {}, 3_000)
        if reply is not None:
            break
    assert reply == {"success": True, "message": "accepted"}
    assert bench.run_until(
        lambda: bench.samples("/safety_state")[-1:] == [{"data": "SAFETY_NORMAL"}], 3_000
    )


# A literal 1 % bit error rate: each byte keeps all 8 bits with 0.99**8, so 7.7 % of bytes are
# hit (one flip each: two flips in a byte are 35x rarer and look the same to the CRC).
LITERAL_1PCT_BER_AS_BYTE_RATE = 1 - 0.99**8


@pytest.mark.slow
@pytest.mark.req("NET-UROS")
@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@pytest.mark.req("SAFE-ESTOP")
def test_a_literal_one_percent_bit_error_rate_never_makes_the_robot_unsafe() -> None:
    bench = make_uros_bench(seed=5)
    assert bench.run_until(
        lambda: bench.node.ready and bench.node.firmware.core.state is S.SAFETY_NORMAL, 20_000
    )
    fw = bench.node.firmware
    limit = fw.safety_get_speed_limit()
    bench.up.bit_error_rate = bench.down.bit_error_rate = LITERAL_1PCT_BER_AS_BYTE_RATE
    for _ in range(30):  # 3 s of a joystick pushed past the limit, at 10 Hz, through the noise
        cmd_vel(bench, vx=3.0)
        for _ in range(10):
            bench.run_ms(10)
            rims = [abs(wheel_rim_speed_mps(w)) for w in bench.runner.board.wheel_speeds_radps()]
            assert max(rims) <= limit * 1.05
            if duty(bench) > 0:
                last = fw.core.status().last_command
                assert last is not None and bench.now_us - last.t_us <= 510_000
    assert bench.up.corrupted > 0 and bench.down.corrupted > 0
    # the E-stop does not depend on the link at all
    bench.runner.board.press_button()
    bench.run_ms(120)
    assert fw.core.state is S.SAFETY_ESTOPPED and duty(bench) == 0.0
    for _ in range(5):
        cmd_vel(bench, vx=0.5)
        bench.run_ms(100)
        assert duty(bench) == 0.0
    # a clean cable again: the session recovers and the rules are as before
    bench.up.bit_error_rate = bench.down.bit_error_rate = 0.0
    bench.runner.board.release_button()
    bench.run_ms(200)
    assert fw.core.state is S.SAFETY_RECOVERY_PENDING
    assert fw.safety_confirm_reset("test").value == "accepted"
    assert bench.run_until(lambda: bench.node.ready, 20_000)
    assert bench.run_until(lambda: cmd_vel(bench, vx=0.3) > 0 and duty(bench) > 0, 5_000)
