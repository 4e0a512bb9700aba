"""The fault and instrument board's driver (rig/faultboard.py): against the simulated MCP23017s
and INA219 wired to a simulated robot running the firmware (through the SMBus transport), and
against a fake SMBus that raises smbus2's errors (clear errors, nothing left half-set)."""

from __future__ import annotations

import errno
import os
from collections.abc import Callable

import pytest

from firmware_ref.board import MCP_PIN_NFAULT_DRV0, MCP_PIN_RELAY_FB_K1
from firmware_ref.safety import SafetyState
from rig.faultboard import (
    ADS_CONFIG,
    ADS_CONVERSION,
    ADS_OS,
    DUTY_ADC_ADDRS,
    FAULTBOARD_ADDR,
    IODIRA,
    IODIRB,
    LOAD_STEPS,
    MONITOR_ADDR,
    OLATA,
    OLATB,
    SENSE_ADDR,
    FaultBoard,
    FaultBoardError,
    nfault_pulse_samples,
    nfault_pulse_verdict,
)
from rig.sim.bench_board import SimBenchBoard
from rig.sim.mcp23017 import PORT_A, Reg
from rig.sim.runner import SimRunner


# -- against the simulated bench, wired to the firmware on the simulated robot ------------------
class Bench:
    def __init__(self) -> None:
        self.runner = SimRunner(button_bounce=False)
        self.supply_events: list[bool] = []
        self.sim_bench = SimBenchBoard(self.runner.board, on_supply=self.supply_events.append)
        self.runner.boot()
        self.runner.run_for_ms(300)
        assert self.state() is SafetyState.SAFETY_NORMAL
        clock = self.runner.clock
        self.board = FaultBoard(
            self.sim_bench.smbus(),
            sleep=lambda s: self.runner.run_for_us(max(1, round(s * 1e6))),
            monotonic=lambda: clock.now_us() / 1e6,
        )

    def state(self) -> SafetyState:
        return self.runner.firmware.core.state

    def drive(self, vx: float, for_ms: int) -> None:
        for _ in range(for_ms // 100):
            self.runner.firmware.cmd_vel_callback("test", vx, 0.0, 0.0)
            self.runner.run_for_ms(100)


@pytest.fixture
def bench() -> Bench:
    return Bench()


def test_init_releases_every_output_and_the_senses_see_a_healthy_robot(bench: Bench) -> None:
    assert bench.board.outputs() == (0, 0)
    s = bench.board.senses()
    assert s["motor_supply"] and s["k1_output"] and s["estop_loop_closed"] and s["dut_supply"]
    assert set(s["motors"].values()) == {"stopped"}
    supply = bench.board.supply()
    assert supply["current_a"] == pytest.approx(0.0, abs=0.01)
    assert supply["bus_v"] == pytest.approx(7.4, abs=0.05)


def test_direction_senses_follow_the_motor_terminals(bench: Bench) -> None:
    bench.drive(0.4, 300)
    assert set(bench.board.senses()["motors"].values()) == {"forward"}
    bench.drive(-0.4, 300)
    assert set(bench.board.senses()["motors"].values()) == {"reverse"}
    bench.runner.run_for_ms(700)  # cmd_vel timeout: the firmware stops the motors
    assert set(bench.board.senses()["motors"].values()) == {"stopped"}


def test_nfault_output_pulls_the_duts_line_and_a_long_one_stops_the_robot(bench: Bench) -> None:
    dut = bench.runner.board.mcp
    assert dut.pin_level(PORT_A, MCP_PIN_NFAULT_DRV0)
    short = bench.board.nfault("front", ms=12)
    assert short["verdict"] == "ignored" and short["samples"][1] <= 2
    assert dut.pin_level(PORT_A, MCP_PIN_NFAULT_DRV0)  # released after the pulse
    bench.runner.run_for_ms(50)
    assert bench.state() is SafetyState.SAFETY_NORMAL
    long = bench.board.nfault("front", ms=40)
    assert long["verdict"] == "trips" and long["duration_us"] >= 40_000
    bench.runner.run_for_ms(20)
    assert bench.state() is SafetyState.SAFETY_DRIVER_FAULT


def test_relay_mirror_forcing_is_seen_by_the_firmware_as_a_relay_fault(bench: Bench) -> None:
    dut = bench.runner.board.mcp
    bench.board.relay("K1", "stuck_open")  # mirror shorted: reads "released" while energised
    assert not dut.pin_level(PORT_A, MCP_PIN_RELAY_FB_K1)
    bench.runner.run_for_ms(200)
    assert bench.state() is not SafetyState.SAFETY_NORMAL
    bench.board.relay("K1", "welded")  # the channel's two switches are exclusive
    assert bench.board.outputs()[0] == 1 << 2
    bench.board.clear("relay")
    assert bench.board.outputs() == (0, 0)


def test_estop_loop_is_a_press_seen_from_outside(bench: Bench) -> None:
    bench.board.estop_press()
    bench.runner.run_for_ms(100)
    s = bench.board.senses()
    assert not s["estop_loop_closed"] and not s["motor_supply"] and not s["k1_output"]
    assert bench.state() is SafetyState.SAFETY_ESTOPPED
    bench.board.estop_release()
    bench.runner.run_for_ms(100)
    assert bench.board.senses()["estop_loop_closed"]
    assert bench.state() is SafetyState.SAFETY_RECOVERY_PENDING


def test_overcurrent_step_trips_and_the_monitor_sees_the_load_cut(bench: Bench) -> None:
    result = bench.board.current(6.0)
    assert result["load"] == "overcurrent"
    bench.runner.run_for_ms(100)
    assert bench.state() is not SafetyState.SAFETY_NORMAL
    assert not bench.board.senses()["motor_supply"]
    assert bench.board.supply()["current_a"] == pytest.approx(0.0, abs=0.01)


def test_the_monitor_measures_a_load_step() -> None:
    b = Bench()
    b.board.load("thermal_warning")
    b.runner.run_for_ms(2)
    amps = b.board.supply()["current_a"]
    assert amps == pytest.approx(LOAD_STEPS["thermal_warning"].nominal_a(), rel=0.05)
    assert b.runner.board.ina.true_current_a() == pytest.approx(amps, rel=0.01)


def test_thermal_warning_step_warns_but_never_goes_critical() -> None:
    b = Bench()
    b.board.load("thermal_warning")
    b.runner.run_for_ms(25_000)
    status = b.runner.firmware.core.status()
    assert status.thermal_warning and b.state() is SafetyState.SAFETY_NORMAL
    b.runner.run_for_ms(15_000)  # 5 time constants: near its steady state (76 C)
    assert 70 < b.runner.firmware.core.status().temperature_c < 85
    assert b.state() is SafetyState.SAFETY_NORMAL


def test_thermal_critical_step_shuts_down_within_its_time() -> None:
    b = Bench()
    b.board.load("thermal_critical")
    b.runner.run_for_ms(6_000)
    assert b.state() is SafetyState.SAFETY_NORMAL
    b.runner.run_for_ms(6_000)  # ~9 s from ambient to 85 C
    assert b.state() is SafetyState.SAFETY_THERMAL_SHUTDOWN
    assert not b.board.senses()["motor_supply"]  # the relay opened: the load is cut


def test_supply_switch_reports_power_off_and_on(bench: Bench) -> None:
    bench.board.power_cycle(off_ms=200)
    assert bench.supply_events == [False, True]
    bench.board.power_off()
    assert not bench.board.senses()["dut_supply"]
    assert bench.board.supply()["current_a"] == 0.0  # the shunt is before the switch
    bench.board.power_on()
    assert bench.board.senses()["dut_supply"]


def test_close_releases_everything(bench: Bench) -> None:
    bench.board.nfault("rear")
    bench.board.load("thermal_critical")
    bench.board.estop_press()
    bench.board.power_off()
    bench.board.close()
    assert bench.sim_bench.outputs.peek(Reg.OLAT, 0) == 0
    assert bench.sim_bench.outputs.peek(Reg.OLAT, 1) == 0
    assert bench.supply_events == [False, True]
    with pytest.raises(OSError) as info:  # the transport is closed, as smbus2's would be
        bench.board.bus.read_byte_data(FAULTBOARD_ADDR, 0)
    assert info.value.errno == errno.EBADF


def _true_duties(bench: Bench) -> dict[str, float]:
    sim = bench.runner.board
    return {name: sim.motor_output(i).drive if sim.motor_power_present else 0.0
            for i, name in enumerate(("fl", "fr", "rl", "rr"))}


@pytest.mark.parametrize(("vx", "wz"), [(0.5, 0.0), (-0.3, 0.0), (0.2, 1.5), (0.0, -2.0)])
def test_duty_meter_reads_each_motors_signed_duty_at_its_terminals(
    bench: Bench, vx: float, wz: float
) -> None:
    for _ in range(3):
        bench.runner.firmware.cmd_vel_callback("test", vx, 0.0, wz)
        bench.runner.run_for_ms(100)
    truth = _true_duties(bench)
    got = bench.board.duty()
    resolution = got["resolution"]
    assert 0 < resolution < 0.001
    assert got["supply_v"] == pytest.approx(bench.runner.board.battery_voltage_v, abs=0.004)
    assert any(abs(d) > 0.1 for d in truth.values())
    for motor, duty in truth.items():
        assert got["duty"][motor] == pytest.approx(duty, abs=resolution), motor
    if wz:
        assert {d > 0 for d in got["duty"].values()} == {True, False}  # a turn: both signs


def test_duty_meter_reads_zero_once_the_motor_supply_is_cut(bench: Bench) -> None:
    bench.drive(0.5, 300)
    assert min(bench.board.duty()["duty"].values()) > 0.3
    bench.board.estop_press()
    bench.runner.run_for_ms(100)
    assert set(bench.board.duty()["duty"].values()) == {0.0}
    bench.board.power_off()
    assert set(bench.board.duty()["duty"].values()) == {0.0}


def test_duty_meter_uses_single_shot_conversions_on_both_adcs(bench: Bench) -> None:
    before = [adc.conversions for adc in bench.sim_bench.duty_adcs]
    t0 = bench.runner.clock.now_us()
    bench.board.duty()
    assert [adc.conversions - b for adc, b in zip(bench.sim_bench.duty_adcs, before,
                                                  strict=True)] == [2, 2]
    assert bench.runner.clock.now_us() - t0 >= 4 * 1163  # four 860 SPS conversions, in turn


def test_a_nack_from_the_simulated_chip_is_a_clear_error(bench: Bench) -> None:
    bench.sim_bench.bus.inject_nack(SENSE_ADDR)
    with pytest.raises(FaultBoardError, match=r"sense inputs at I2C 0x21.*EREMOTEIO"):
        bench.board.senses()


# -- pulse arithmetic ----------------------------------------------------------------------------
@pytest.mark.parametrize(("ms", "verdict"), [
    (5, "ignored"), (12, "ignored"), (15, "ignored"), (20, "ambiguous"), (25, "ambiguous"),
    (30, "ambiguous"), (35, "trips"), (40, "trips"), (100, "trips"),
])
def test_pulse_verdicts_at_10ms_and_3_cycles(ms: float, verdict: str) -> None:
    assert nfault_pulse_verdict(ms) == verdict


def test_pulse_sample_counts() -> None:
    assert nfault_pulse_samples(19.9) == (1, 2)
    assert nfault_pulse_samples(30) == (3, 3)
    assert nfault_pulse_samples(30.1) == (3, 4)


# -- against a fake SMBus raising smbus2's errors ------------------------------------------------
def oserror(code: int) -> OSError:
    return OSError(code, os.strerror(code))


class FakeSMBus:
    """Registers per (address, register); ``fail(addr, reg, value)`` may return an errno."""

    def __init__(self, present: set[int] | None = None) -> None:
        self.regs: dict[tuple[int, int], int] = {}
        # 16-bit registers (INA219, ADS1115); an ADS1115 config written with OS=1 reads back
        # OS=1: "conversion done" at once
        self.words: dict[tuple[int, int], int] = {}
        self.present = ({FAULTBOARD_ADDR, SENSE_ADDR, MONITOR_ADDR, *DUTY_ADC_ADDRS}
                        if present is None else present)
        self.fail: Callable[[int, int, int | None], int | None] = lambda a, r, v: None
        self.closed = False

    def _check(self, addr: int, reg: int, value: int | None) -> None:
        if addr not in self.present:
            raise oserror(errno.EREMOTEIO)
        code = self.fail(addr, reg, value)
        if code is not None:
            raise oserror(code)

    def write_byte_data(self, addr: int, reg: int, value: int) -> None:
        self._check(addr, reg, value)
        self.regs[(addr, reg)] = value

    def read_byte_data(self, addr: int, reg: int) -> int:
        self._check(addr, reg, None)
        return self.regs.get((addr, reg), 0)

    def read_i2c_block_data(self, addr: int, reg: int, length: int) -> list[int]:
        self._check(addr, reg, None)
        word = self.words.get((addr, reg), 0)
        return [word >> 8 & 0xFF, word & 0xFF][:length]

    def write_i2c_block_data(self, addr: int, reg: int, data: list[int]) -> None:
        self._check(addr, reg, None)
        self.words[(addr, reg)] = data[0] << 8 | data[1]

    def close(self) -> None:
        self.closed = True

    def latches(self) -> tuple[int, int]:
        return (self.regs.get((FAULTBOARD_ADDR, OLATA), 0),
                self.regs.get((FAULTBOARD_ADDR, OLATB), 0))


def test_init_makes_every_output_pin_an_output_released() -> None:
    bus = FakeSMBus()
    board = FaultBoard(bus)
    assert bus.regs[(FAULTBOARD_ADDR, IODIRA)] == 0 and bus.regs[(FAULTBOARD_ADDR, IODIRB)] == 0
    assert board.outputs() == (0, 0)


@pytest.mark.parametrize(("code", "name"), [
    (errno.EREMOTEIO, "EREMOTEIO: no ACK"), (errno.ETIMEDOUT, "ETIMEDOUT: bus timeout"),
    (errno.EAGAIN, "EAGAIN: arbitration lost"),
])
def test_missing_or_hung_board_is_a_one_line_error(code: int, name: str) -> None:
    bus = FakeSMBus()
    bus.fail = lambda a, r, v: code
    with pytest.raises(FaultBoardError) as info:
        FaultBoard(bus)
    assert "no fault board at I2C 0x20" in str(info.value) and name in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_sense_chip_is_named_and_the_outputs_stay_released() -> None:
    bus = FakeSMBus(present={FAULTBOARD_ADDR, MONITOR_ADDR, *DUTY_ADC_ADDRS})
    with pytest.raises(FaultBoardError, match=r"sense inputs at I2C 0x21.*EREMOTEIO"):
        FaultBoard(bus)
    assert bus.latches() == (0, 0)
    # a board without the sense chip is fine when told so
    board = FaultBoard(bus, sense_address=None)
    with pytest.raises(FaultBoardError, match="no sense inputs"):
        board.senses()


def test_a_failed_write_leaves_the_outputs_as_they_were() -> None:
    bus = FakeSMBus()
    board = FaultBoard(bus)
    board.nfault("front")
    board.load("overcurrent")
    before = bus.latches()
    # port A goes through, port B fails: release_all must put port A back
    bus.fail = lambda a, r, v: errno.EREMOTEIO if r == OLATB else None
    with pytest.raises(FaultBoardError, match="outputs left as they were"):
        board.release_all()
    assert bus.latches() == before
    assert board.state()["latches"] == list(before)
    bus.fail = lambda a, r, v: None
    board.release_all()
    assert bus.latches() == (0, 0)


def test_a_failed_roll_back_releases_everything() -> None:
    bus = FakeSMBus()
    board = FaultBoard(bus)
    board.nfault("front")
    board.load("overcurrent")
    calls = {"n": 0}

    def flaky(addr: int, reg: int, value: int | None) -> int | None:
        # the new port A goes in, port B fails, the roll-back of port A fails too
        if reg == OLATA and value is not None:
            calls["n"] += 1
            return errno.ETIMEDOUT if calls["n"] == 2 else None
        return errno.EREMOTEIO if reg == OLATB and value != 0 else None

    bus.fail = flaky
    with pytest.raises(FaultBoardError, match="every output was released"):
        board._apply(0b10, 0b10)
    assert bus.latches() == (0, 0)


def test_a_timed_pulse_whose_end_fails_releases_everything() -> None:
    bus = FakeSMBus()
    now = {"t": 0.0}

    def sleep(s: float) -> None:
        now["t"] += s
        bus.fail = lambda a, r, v: errno.EREMOTEIO if (r, v) == (OLATA, 0) else None

    board = FaultBoard(bus, sleep=sleep, monotonic=lambda: now["t"])
    board.load("thermal_warning")
    with pytest.raises(FaultBoardError, match="every output released"):
        board.nfault("rear", ms=40)
    bus.fail = lambda a, r, v: None
    assert board.outputs()[1] == 0  # the load step was released with it


def test_impossible_faults_are_one_line_errors() -> None:
    board = FaultBoard(FakeSMBus())
    with pytest.raises(FaultBoardError, match="cannot make relay"):
        board.relay("K3", "welded")
    with pytest.raises(FaultBoardError, match="in ms, not control cycles"):
        board.nfault("front", cycles=2)
    with pytest.raises(FaultBoardError, match="unknown driver"):
        board.nfault("middle")
    with pytest.raises(FaultBoardError, match="0 < ms"):
        board.nfault("front", ms=5000)
    with pytest.raises(FaultBoardError, match="no load step near 1 A"):
        board.current(1.0)
    with pytest.raises(FaultBoardError, match="no load step 'x'"):
        board.load("x")
    with pytest.raises(FaultBoardError, match="i2c-N"):
        FaultBoard.open("spi0")
    assert board.outputs() == (0, 0)


def test_read_errors_name_the_chip() -> None:
    bus = FakeSMBus()
    board = FaultBoard(bus)
    bus.fail = lambda a, r, v: errno.EREMOTEIO if a == MONITOR_ADDR else None
    with pytest.raises(FaultBoardError, match=r"current monitor at I2C 0x40.*EREMOTEIO"):
        board.supply()


def test_estop_actuator_keeps_the_other_outputs() -> None:
    bus = FakeSMBus()
    board = FaultBoard(bus)
    board.current(6.0)
    board.estop_press()
    assert board.estop_pressed
    assert bus.regs[(FAULTBOARD_ADDR, OLATB)] == 0b11  # load switch kept, loop opened
    board.estop_release()
    assert not board.estop_pressed
    assert bus.regs[(FAULTBOARD_ADDR, OLATB)] == 0b01
    board.estop_press()
    board.close()
    assert board.outputs() == (0, 0) and bus.closed


def test_duty_from_the_adc_codes_and_the_bus_voltage() -> None:
    bus = FakeSMBus()
    board = FaultBoard(bus)
    bus.words[(MONITOR_ADDR, 0x02)] = round(7.4 / 4e-3) << 3
    # 0x48 AIN0-AIN1 (FL): +0.925 V at the ADC = 3.7 V at the terminals = duty +0.5
    bus.words[(DUTY_ADC_ADDRS[0], ADS_CONVERSION)] = round(0.925 / 2.048 * 32768)
    bus.words[(DUTY_ADC_ADDRS[1], ADS_CONVERSION)] = 0x10000 - round(0.4625 / 2.048 * 32768)
    got = board.duty()
    assert got["duty"]["fl"] == pytest.approx(0.5, abs=got["resolution"])
    assert got["duty"]["rl"] == pytest.approx(-0.25, abs=got["resolution"])
    # the last config written to each ADC: single-shot, OS set, its second pair (AIN2-AIN3)
    for adc in DUTY_ADC_ADDRS:
        assert bus.words[(adc, ADS_CONFIG)] & 0xF100 == ADS_OS | 0b011 << 12 | 0x100


@pytest.mark.parametrize(("code", "name"), [
    (errno.EREMOTEIO, "EREMOTEIO: no ACK"), (errno.ETIMEDOUT, "ETIMEDOUT: bus timeout"),
    (errno.EIO, "EIO: I/O error"),
])
def test_a_duty_adc_error_is_one_line_and_leaves_the_outputs(code: int, name: str) -> None:
    bus = FakeSMBus()
    board = FaultBoard(bus)
    board.nfault("front")
    board.estop_press()
    before = bus.latches()
    bus.fail = lambda a, r, v: code if a == DUTY_ADC_ADDRS[1] else None
    with pytest.raises(FaultBoardError) as info:
        board.duty()
    assert "duty ADC at I2C 0x49" in str(info.value) and name in str(info.value)
    assert "\n" not in str(info.value)
    assert bus.latches() == before and board.state()["latches"] == list(before)
    bus.fail = lambda a, r, v: None
    assert set(board.duty()["duty"]) == {"fl", "fr", "rl", "rr"}  # the bus works again


def test_a_conversion_that_never_finishes_is_a_clear_error() -> None:
    bus = FakeSMBus()
    now = {"t": 0.0}

    def sleep(s: float) -> None:
        now["t"] += s

    board = FaultBoard(bus, sleep=sleep, monotonic=lambda: now["t"])
    real_read = bus.read_i2c_block_data

    def hung(addr: int, reg: int, length: int) -> list[int]:
        if addr in DUTY_ADC_ADDRS and reg == ADS_CONFIG:
            return [0x05, 0xE3]  # OS = 0: converting, forever
        return real_read(addr, reg, length)

    bus.read_i2c_block_data = hung  # type: ignore[method-assign]
    with pytest.raises(FaultBoardError, match=r"duty ADC at I2C 0x48 did not finish"):
        board.duty()
    assert 0.05 <= now["t"] < 0.1


def test_missing_duty_adcs_are_named_and_a_board_without_them_is_told() -> None:
    bus = FakeSMBus(present={FAULTBOARD_ADDR, SENSE_ADDR, MONITOR_ADDR, DUTY_ADC_ADDRS[0]})
    with pytest.raises(FaultBoardError, match=r"duty ADC at I2C 0x49.*EREMOTEIO"):
        FaultBoard(bus)
    assert bus.latches() == (0, 0)
    board = FaultBoard(bus, duty_addresses=None)
    with pytest.raises(FaultBoardError, match="no duty ADCs"):
        board.duty()
    no_monitor = FaultBoard(FakeSMBus(), monitor_address=None)
    with pytest.raises(FaultBoardError, match="divides by the supply voltage"):
        no_monitor.duty()


def test_terminals_live_while_the_supply_reads_zero_is_a_wiring_error() -> None:
    bus = FakeSMBus()
    board = FaultBoard(bus)
    bus.words[(DUTY_ADC_ADDRS[0], ADS_CONVERSION)] = 8000
    with pytest.raises(FaultBoardError, match="check the duty meter's dividers"):
        board.duty()
    bus.words[(DUTY_ADC_ADDRS[0], ADS_CONVERSION)] = 0
    assert set(board.duty()["duty"].values()) == {0.0}
