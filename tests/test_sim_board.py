"""SimBoard as a whole: the BoardIO it hands out, power path, brown-out, ground truth, speed."""

from __future__ import annotations

import time

import pytest

from firmware_ref.board import BoardIO
from firmware_ref.drivers.drv8833 import Drv8833Motors
from firmware_ref.drivers.ina219 import Ina219
from firmware_ref.drivers.mcp23017 import Mcp23017, Mcp23017ConfigLost
from firmware_ref.hal import (
    DigitalIn,
    DigitalOut,
    EchoTimer,
    Flash,
    I2CBus,
    PulseCounter,
    PwmOut,
    SteppedClock,
)
from firmware_ref.scheduler import Scheduler, advance_to
from rig.sim.board import SimBoard


class Bench:
    def __init__(self) -> None:
        self.clock = SteppedClock()
        self.scheduler = Scheduler(self.clock)
        self.board = SimBoard(self.clock, self.scheduler)
        io = self.board.io
        self.mcp = Mcp23017(io.i2c)
        self.ina = Ina219(io.i2c)
        self.mcp.init()
        self.ina.init()
        self.motors = Drv8833Motors(io.motors, io.driver_nsleep)

    def power_up(self) -> None:
        for coil in self.board.io.relay_coils:
            coil.write(True)
        self.motors.sleep(False)
        self.run_for(10_000)

    def run_for(self, delta_us: int) -> None:
        advance_to(self.clock, self.scheduler, self.clock.now_us() + delta_us)


def test_io_satisfies_the_hal_protocols() -> None:
    io = Bench().board.io
    assert isinstance(io, BoardIO)
    assert isinstance(io.i2c, I2CBus)
    assert isinstance(io.estop_button, DigitalIn)
    assert all(isinstance(c, DigitalOut) for c in io.relay_coils)
    assert isinstance(io.driver_nsleep, DigitalOut)
    assert all(isinstance(p, PwmOut) for m in io.motors for p in (m.in1, m.in2))
    assert all(isinstance(e, PulseCounter) for e in io.encoders)
    assert isinstance(io.ultrasonic, EchoTimer)
    assert isinstance(io.flash, Flash)


def test_ina219_measures_motor_current_plus_injection() -> None:
    bench = Bench()
    bench.power_up()
    bench.board.jam_motor(0)
    bench.motors.set_motor(0, 1.0)
    bench.run_for(50_000)
    reading = bench.ina.read()
    truth = bench.board.ina_true_current_a
    assert truth > 0.9
    assert reading.current_a == pytest.approx(truth, abs=0.002)
    bench.board.inject_current(2.0)
    bench.run_for(2_000)
    loaded = bench.board.ina_true_current_a
    assert loaded == pytest.approx(truth + 2.0, abs=0.05)  # the stalled motor sees the sag
    reading = bench.ina.read()
    assert reading.current_a == pytest.approx(loaded, abs=0.002)
    # the pack sags under the load the shunt sees
    assert reading.bus_voltage_v == pytest.approx(7.4 - loaded * 0.05, abs=0.01)


@pytest.mark.req("SAFE-THERMAL")
def test_current_ramp_seen_by_driver() -> None:
    bench = Bench()
    bench.board.inject_current_ramp(0.0, 6.0, 600_000)
    seen = []
    for _ in range(8):
        bench.run_for(100_000)
        seen.append(bench.ina.read().current_a)
    assert seen[:6] == pytest.approx([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], abs=0.01)
    assert seen[6:] == pytest.approx([6.0, 6.0], abs=0.001)


def test_brownout_sags_then_recovers() -> None:
    bench = Bench()
    bench.board.brownout(6.0, 50_000)
    bench.run_for(2_000)
    assert bench.ina.read().bus_voltage_v == pytest.approx(6.0, abs=0.004)
    bench.run_for(50_000)
    assert bench.ina.read().bus_voltage_v == pytest.approx(7.4, abs=0.004)
    bench.mcp.read_inputs()  # above 4 V the logic supply held


def test_deep_brownout_resets_the_i2c_chips() -> None:
    bench = Bench()
    bench.power_up()
    bench.board.brownout(3.0, 20_000)
    bench.run_for(30_000)
    with pytest.raises(Mcp23017ConfigLost):
        bench.mcp.read_inputs()
    assert not bench.ina.calibration_intact()
    bench.mcp.read_inputs()  # the driver re-initialised the expander
    bench.ina.init()
    assert bench.ina.calibration_intact()
    assert bench.ina.read().bus_voltage_v > 7.0


def test_motor_outputs_drop_when_vm_is_below_uvlo() -> None:
    bench = Bench()
    bench.power_up()
    bench.motors.set_motor(1, 0.5)
    assert bench.board.motor_output(1).powered
    bench.board.brownout(2.0, None)
    assert not bench.board.motor_output(1).powered
    bench.board.clear_brownout()
    assert bench.board.motor_output(1).powered


def test_ground_truth_while_driving() -> None:
    bench = Bench()
    bench.power_up()
    bench.board.set_obstacle_distance(3.0)
    for i in range(4):
        bench.motors.set_motor(i, 0.6)
    bench.run_for(1_000_000)
    b = bench.board
    assert b.motor_power_present
    assert b.motor_drive_duties() == pytest.approx((0.6, 0.6, 0.6, 0.6), abs=1e-3)
    assert all(s > 20 for s in b.wheel_speeds_radps())
    assert all(c > 1_000 for c in b.encoder_counts())
    assert b.pose.x_m > 0.5
    assert b.obstacle_distance_m == pytest.approx(3.0 - b.pose.x_m)
    assert not b.button_pressed
    assert b.relay_state(0).main_closed and not b.relay_state(0).mirror_closed
    bench.motors.stop_all()
    assert b.motor_drive_duties() == (0.0, 0.0, 0.0, 0.0)
    assert b.motor_output(0).mode == "brake"


def test_unknown_i2c_address_on_the_board() -> None:
    bench = Bench()
    with pytest.raises(OSError) as info:
        bench.board.io.i2c.read_byte_data(0x41, 0)
    assert info.value.errno == 121


def test_physics_is_cheap() -> None:
    bench = Bench()
    bench.power_up()
    for i in range(4):
        bench.motors.set_motor(i, 0.5)
    start = time.perf_counter()
    bench.run_for(1_000_000)  # 1000 physics ticks
    elapsed = time.perf_counter() - start
    assert elapsed < 1.0, f"1 s of simulated time took {elapsed:.2f} s of CPU"


def test_stop_cancels_the_physics_tick() -> None:
    bench = Bench()
    bench.board.stop()
    assert bench.scheduler.next_deadline_us() is None
