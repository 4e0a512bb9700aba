"""DRV8833 chips, motors and encoders in the sim: truth table, power gating, model, faults."""

from __future__ import annotations

import pytest

from firmware_ref.drivers.drv8833 import Decay, Drv8833Motors
from firmware_ref.drivers.mcp23017 import Mcp23017
from firmware_ref.hal import SteppedClock
from firmware_ref.scheduler import Scheduler, advance_to
from rig.sim.board import SimBoard
from rig.sim.motors import MotorParams


class Bench:
    def __init__(self, params: MotorParams | None = None, power: bool = True) -> None:
        self.clock = SteppedClock()
        self.scheduler = Scheduler(self.clock)
        self.board = SimBoard(self.clock, self.scheduler, motor_params=params)
        self.motors = Drv8833Motors(self.board.io.motors, self.board.io.driver_nsleep)
        self.mcp = Mcp23017(self.board.io.i2c)
        self.mcp.init()
        if power:
            for coil in self.board.io.relay_coils:
                coil.write(True)
            self.motors.sleep(False)
            self.run_for(10_000)

    def run_for(self, delta_us: int) -> None:
        advance_to(self.clock, self.scheduler, self.clock.now_us() + delta_us)


@pytest.mark.parametrize(
    ("duty", "decay", "mode"),
    [
        (0.6, Decay.FAST, "forward"),
        (0.6, Decay.SLOW, "forward"),
        (-0.6, Decay.FAST, "reverse"),
        (-0.6, Decay.SLOW, "reverse"),
        (0.0, Decay.SLOW, "brake"),
        (0.0, Decay.FAST, "coast"),
    ],
)
def test_truth_table_reaches_the_motor(duty: float, decay: Decay, mode: str) -> None:
    bench = Bench()
    for i in range(4):
        bench.motors.set_motor(i, duty, decay)
    out = bench.board.motor_output(1)
    assert out.mode == mode and out.powered
    assert out.drive == pytest.approx(duty, abs=1e-3)
    bench.run_for(500_000)
    speeds = bench.board.wheel_speeds_radps()
    if duty > 0:
        assert all(s > 10 for s in speeds)
    elif duty < 0:
        assert all(s < -10 for s in speeds)
    else:
        assert speeds == (0.0, 0.0, 0.0, 0.0)


def test_brake_stops_faster_than_coast() -> None:
    results = {}
    for decay in (Decay.SLOW, Decay.FAST):
        bench = Bench()
        bench.motors.set_motor(0, 1.0)
        bench.run_for(500_000)
        bench.motors.set_motor(0, 0.0, decay)
        bench.run_for(100_000)
        results[decay] = bench.board.wheel_speeds_radps().fl
    assert results[Decay.SLOW] < 0.2 * results[Decay.FAST]


def test_slow_decay_speed_is_linear_in_duty() -> None:
    bench = Bench()
    bench.motors.set_motor(0, 0.25)
    bench.motors.set_motor(1, 0.75)
    bench.run_for(1_000_000)
    s = bench.board.wheel_speeds_radps()
    assert s.fr / s.fl == pytest.approx(3.0, rel=0.01)
    assert s.fr == pytest.approx(0.75 * 45.0 * bench.board.battery_voltage_v / 7.4, rel=0.02)


def test_no_output_without_relay_power_or_asleep() -> None:
    bench = Bench(power=False)
    bench.motors.sleep(False)
    bench.motors.set_motor(0, 1.0)
    bench.run_for(200_000)
    assert not bench.board.motor_output(0).powered
    assert bench.board.motor_drive_duties() == (0.0, 0.0, 0.0, 0.0)
    assert bench.board.wheel_speeds_radps().fl == 0.0
    for coil in bench.board.io.relay_coils:
        coil.write(True)
    bench.motors.sleep(True)
    bench.run_for(200_000)
    assert bench.board.wheel_speeds_radps().fl == 0.0
    bench.motors.sleep(False)
    bench.run_for(999)
    assert not bench.board.motor_output(0).powered  # t_WAKE not yet over
    bench.run_for(1)
    assert bench.board.motor_output(0).powered


def test_encoder_counts_follow_wheel_rotation_and_wrap() -> None:
    bench = Bench()
    bench.motors.set_motor(2, 1.0)
    bench.run_for(5_000_000)
    total = bench.board.encoder_counts()[2]
    assert total > 40_000  # more than the 16-bit counter holds
    raw = bench.board.io.encoders[2].get_count()
    assert -32768 <= raw <= 32767
    assert (raw - total) % 65536 == 0


def test_supply_current_stall_and_steady_state() -> None:
    bench = Bench()
    bench.board.jam_motor(0)
    bench.motors.set_motor(0, 1.0)
    bench.run_for(100_000)
    v = bench.board.battery_voltage_v
    assert bench.board.motor_supply_current_a == pytest.approx(0.9 * v / 7.4 + 0.1, rel=0.02)
    bench.board.jam_motor(0, False)
    bench.run_for(1_000_000)
    assert bench.board.motor_supply_current_a == pytest.approx(0.1, abs=0.02)


@pytest.mark.req("SAFE-NFAULT")
def test_nfault_for_n_cycles_then_releases() -> None:
    bench = Bench()
    bench.motors.set_motor(0, 0.5)
    bench.board.nfault_inject_cycles(0, cycles=2, period_us=10_000)
    start = bench.clock.now_us()
    assert bench.mcp.read_inputs().nfault_drv0
    assert not bench.board.motor_output(0).powered  # a fault disables the bridges
    assert bench.board.motor_output(2).powered  # the other chip is unaffected
    advance_to(bench.clock, bench.scheduler, start + 19_999)
    assert bench.mcp.read_inputs().nfault_drv0
    advance_to(bench.clock, bench.scheduler, start + 20_000)
    assert not bench.mcp.read_inputs().nfault_drv0
    assert bench.board.motor_output(0).powered


@pytest.mark.req("SAFE-NFAULT")
def test_nfault_permanent_until_cleared() -> None:
    bench = Bench()
    bench.board.nfault_inject(1)
    bench.run_for(5_000_000)
    assert bench.mcp.read_inputs().nfault_drv1
    bench.board.nfault_clear(1)
    assert not bench.mcp.read_inputs().nfault_drv1


def test_over_current_trips_ocp_and_asserts_nfault() -> None:
    bench = Bench(params=MotorParams(stall_current_a=3.0))
    bench.board.jam_motor(3)
    bench.motors.set_motor(3, 1.0)
    bench.run_for(1_000)
    drv = bench.board.drivers[1]
    assert drv.ocp_trips >= 1
    assert bench.mcp.read_inputs().nfault_drv1
    bench.board.jam_motor(3, False)
    bench.motors.coast(3)
    bench.run_for(2_000)
    assert not bench.mcp.read_inputs().nfault_drv1  # auto-retry after t_RETRY


def test_fault_api_validates() -> None:
    bench = Bench(power=False)
    with pytest.raises(ValueError, match="DRV8833 index"):
        bench.board.nfault_inject(2, 10)
    with pytest.raises(ValueError, match="positive"):
        bench.board.nfault_inject_cycles(0, 0, 10_000)
