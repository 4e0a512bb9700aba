"""E-stop button model: bounce within 5 ms, every edge reaches the ISR, the coils are cut."""

from __future__ import annotations

from firmware_ref.hal import SteppedClock
from firmware_ref.scheduler import Scheduler, advance_to
from rig.sim.board import SimBoard


def make(seed: int = 0) -> tuple[SteppedClock, Scheduler, SimBoard, list[tuple[int, bool]]]:
    clock = SteppedClock()
    scheduler = Scheduler(clock)
    board = SimBoard(clock, scheduler, seed=seed)
    edges: list[tuple[int, bool]] = []
    board.io.estop_button.set_edge_callback(lambda level: edges.append((clock.now_us(), level)))
    return clock, scheduler, board, edges


def test_press_bounces_then_settles_pressed() -> None:
    clock, scheduler, board, edges = make()
    advance_to(clock, scheduler, 1_000)
    board.press_button()
    advance_to(clock, scheduler, 10_000)
    assert len(edges) >= 3 and len(edges) % 2 == 1
    assert edges[0] == (1_000, True)
    assert all(1_000 <= t < 6_000 for t, _ in edges)
    assert [lvl for _, lvl in edges] == [i % 2 == 0 for i in range(len(edges))]
    assert board.io.estop_button.read() is True and board.button_pressed


def test_release_bounces_then_settles_released() -> None:
    clock, scheduler, board, edges = make()
    board.press_button()
    advance_to(clock, scheduler, 100_000)
    edges.clear()
    board.release_button()
    advance_to(clock, scheduler, 200_000)
    assert len(edges) >= 3 and edges[-1][1] is False
    assert edges[-1][0] - edges[0][0] < 5_000
    assert board.io.estop_button.read() is False


def test_bounce_is_deterministic_per_seed() -> None:
    runs = []
    for seed in (7, 7, 8):
        clock, scheduler, board, edges = make(seed)
        board.press_button()
        advance_to(clock, scheduler, 10_000)
        runs.append(edges)
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def test_coil_supply_follows_the_contact() -> None:
    clock, scheduler, board, _ = make()
    board.io.relay_coils[0].write(True)
    advance_to(clock, scheduler, 10_000)
    assert board.relay_state(0).coil_energised
    board.press_button()
    advance_to(clock, scheduler, 10_000)  # the first edge runs at the press instant
    assert board.button.contact_open
    assert not board.relay_state(0).coil_energised


def test_pressing_again_while_pressed_is_a_no_op() -> None:
    clock, scheduler, board, edges = make()
    board.press_button()
    advance_to(clock, scheduler, 10_000)
    n = len(edges)
    board.press_button()
    advance_to(clock, scheduler, 20_000)
    assert len(edges) == n
