"""Safety relay model: timing, the E-stop's series cut, and every failure mode's signature."""

from __future__ import annotations

import pytest

from firmware_ref.drivers.mcp23017 import Mcp23017
from firmware_ref.hal import SteppedClock
from firmware_ref.scheduler import Scheduler, advance_to
from rig.sim.board import SimBoard
from rig.sim.relay import RelayChannel, RelayFailure


def make() -> tuple[SteppedClock, Scheduler, SimBoard, Mcp23017]:
    clock = SteppedClock()
    scheduler = Scheduler(clock)
    board = SimBoard(clock, scheduler, button_bounce=False)
    mcp = Mcp23017(board.io.i2c)
    mcp.init()
    return clock, scheduler, board, mcp


def test_operate_and_release_timing_with_break_before_make() -> None:
    clock = SteppedClock()
    k = RelayChannel("K1", clock)
    k.set_commanded(True)
    clock.set_us(3_999)
    assert k.mirror_closed() and not k.main_closed()
    clock.set_us(4_000)  # NC breaks 1 ms before NO makes
    assert not k.mirror_closed() and not k.main_closed()
    clock.set_us(5_000)
    assert k.main_closed()
    k.set_commanded(False)
    clock.set_us(7_999)
    assert k.main_closed()
    clock.set_us(8_000)  # released 3 ms after the coil dropped
    assert not k.main_closed() and not k.mirror_closed()
    clock.set_us(9_000)
    assert k.mirror_closed()


def test_supply_bounce_delays_pull_in() -> None:
    clock = SteppedClock()
    k = RelayChannel("K1", clock)
    k.set_commanded(True)
    k.set_supply(False)
    for t in (1_000, 1_300, 2_000, 2_400):  # contact chatter
        clock.set_us(t)
        k.set_supply(t in (1_000, 2_000))
    clock.set_us(2_500)
    k.set_supply(True)
    clock.set_us(7_499)
    assert not k.main_closed()
    clock.set_us(7_500)
    assert k.main_closed()


@pytest.mark.req("SAFE-ESTOP")
def test_button_cuts_coils_whatever_the_gpio_says() -> None:
    clock, scheduler, board, mcp = make()
    for coil in board.io.relay_coils:
        coil.write(True)
    advance_to(clock, scheduler, 10_000)
    assert board.motor_power_present
    board.press_button()
    advance_to(clock, scheduler, 14_000)  # release 3 ms + mirror 1 ms
    assert all(c.level() for c in board.io.relay_coils)  # software still says "on"
    assert not board.relay_state(0).coil_energised
    assert not board.motor_power_present
    assert mcp.read_inputs().relay_fb_k1 is False
    board.release_button()
    advance_to(clock, scheduler, 20_000)
    assert board.motor_power_present


def test_power_needs_both_channels_in_series() -> None:
    clock, scheduler, board, _ = make()
    board.io.relay_coils[0].write(True)
    advance_to(clock, scheduler, 10_000)
    assert board.relay_state(0).main_closed and not board.motor_power_present
    board.io.relay_coils[1].write(True)
    advance_to(clock, scheduler, 20_000)
    assert board.motor_power_present


@pytest.mark.req("SAFE-RELAY")
def test_stuck_open_is_seen_while_energised() -> None:
    clock, scheduler, board, mcp = make()
    board.relay_fail(0, RelayFailure.STUCK_OPEN)
    advance_to(clock, scheduler, 10_000)
    assert mcp.read_inputs().relay_fb_k1 is False  # released: consistent, undetectable
    board.io.relay_coils[0].write(True)
    board.io.relay_coils[1].write(True)
    advance_to(clock, scheduler, 20_000)
    inputs = mcp.read_inputs()
    assert inputs.relay_fb_k1 is False  # commanded on, mirror says released: mismatch
    assert inputs.relay_fb_k2 is True
    assert not board.motor_power_present
    board.relay_clear(0)
    advance_to(clock, scheduler, 30_000)
    assert mcp.read_inputs().relay_fb_k1 and board.motor_power_present


@pytest.mark.req("SAFE-RELAY")
def test_stuck_closed_is_seen_while_released() -> None:
    clock, scheduler, board, mcp = make()
    board.relay_fail(1, RelayFailure.STUCK_CLOSED)
    advance_to(clock, scheduler, 1_000)
    assert mcp.read_inputs().relay_fb_k2 is True  # commanded off, mirror says energised
    assert board.relay_state(1).main_closed
    board.relay_clear(1)
    advance_to(clock, scheduler, 10_000)
    assert mcp.read_inputs().relay_fb_k2 is False


@pytest.mark.req("SAFE-RELAY")
def test_welded_holds_on_next_close_and_mirror_stays_open() -> None:
    clock, scheduler, board, mcp = make()
    board.relay_fail(0, RelayFailure.WELDED)
    advance_to(clock, scheduler, 10_000)
    assert mcp.read_inputs().relay_fb_k1 is False  # not welded until the contacts make
    board.io.relay_coils[0].write(True)
    advance_to(clock, scheduler, 20_000)
    assert mcp.read_inputs().relay_fb_k1 is True  # energised: looks normal
    board.io.relay_coils[0].write(False)
    advance_to(clock, scheduler, 40_000)
    state = board.relay_state(0)
    assert not state.coil_energised and state.main_closed and not state.mirror_closed
    assert mcp.read_inputs().relay_fb_k1 is True  # released but mirror open: mismatch


@pytest.mark.req("SAFE-RELAY")
@pytest.mark.parametrize(
    "failure", [RelayFailure.STUCK_OPEN, RelayFailure.STUCK_CLOSED, RelayFailure.WELDED]
)
def test_boot_self_test_toggle_exposes_every_failure(failure: RelayFailure) -> None:
    """Energise then release each channel alone; a mismatch must show in one of the phases."""
    clock, scheduler, board, mcp = make()
    board.relay_fail(0, failure)
    t = 0
    mismatches = 0
    for channel in (0, 1):
        for level in (True, False):
            board.io.relay_coils[channel].write(level)
            t += 10_000
            advance_to(clock, scheduler, t)
            inputs = mcp.read_inputs()
            seen = (inputs.relay_fb_k1, inputs.relay_fb_k2)
            expected = (level and channel == 0, level and channel == 1)
            mismatches += seen != expected
    assert mismatches >= 1


def test_healthy_toggle_has_no_mismatch() -> None:
    clock, scheduler, board, mcp = make()
    t = 0
    for channel in (0, 1):
        for level in (True, False):
            board.io.relay_coils[channel].write(level)
            t += 10_000
            advance_to(clock, scheduler, t)
            inputs = mcp.read_inputs()
            assert (inputs.relay_fb_k1, inputs.relay_fb_k2) == (
                level and channel == 0,
                level and channel == 1,
            )


def test_bad_channel_refused() -> None:
    _, _, board, _ = make()
    with pytest.raises(ValueError, match="relay channel"):
        board.relay_fail(2, RelayFailure.WELDED)
