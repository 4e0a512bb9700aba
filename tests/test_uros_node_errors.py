"""An exception in the micro-ROS node on the board thread is logged (type and place, never
its message) and counted in the bench API's counters, and the board goes on: its control
loop, the bench API and the node's next steps all keep running. It used to end in a
Future nobody read (the UART path) or take the board thread down (the spin timer)."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import pytest

from firmware_ref.uros.node import UrosNode
from rig.emulator.bench_api import BenchClient
from rig.emulator.board import EmulatorOptions, PortPlan
from rig.emulator.faults import BenchActions
from rig.emulator.process import InProcessEmulator
from rig.emulator.uros_service import UrosService

SECRET = "s3cr3t-sample-text"


class Flaky:
    """Makes the next ``n`` calls of a node method raise, then lets it run."""

    def __init__(self, original: object, n: int) -> None:
        self.original = original
        self.left = n

    def __call__(self, *args: object) -> None:
        if self.left > 0:
            self.left -= 1
            raise RuntimeError(f"injected failure quoting {SECRET}")
        assert callable(self.original)
        self.original(*args)


@pytest.fixture
def emu(tmp_path: Path) -> Iterator[InProcessEmulator]:
    options = EmulatorOptions(
        state_dir=tmp_path / "state", clock="stepped", ports=PortPlan.from_base(0), pace=False
    )
    with InProcessEmulator(options, services=[UrosService()]) as e:
        yield e


def _service(emu: InProcessEmulator) -> UrosService:
    (service,) = [s for s in emu.board.services if isinstance(s, UrosService)]
    return service


def test_failing_node_steps_are_logged_counted_and_the_board_goes_on(
    emu: InProcessEmulator, caplog: pytest.LogCaptureFixture
) -> None:
    client = BenchClient(emu.ready["control"])
    actions = BenchActions(client)
    try:
        actions.advance_ms(50)
        node = _service(emu).node
        assert isinstance(node, UrosNode)
        node._spin = Flaky(node._spin, 3)  # type: ignore[method-assign]
        node._receive = Flaky(node._receive, 2)  # type: ignore[method-assign,assignment]
        ticks = actions.ground_truth()["safety"]["counters"]["ticks"]
        with caplog.at_level(logging.ERROR, logger="rig.emulator.uros"):
            actions.advance_ms(100)  # 20 spins: 3 fail
            # bytes on the UART reach the node on the board thread (the Future path)
            for _ in range(2):
                emu.board.executor.call(lambda: emu.board._uart_received(b"\x7e\x00"))
            actions.advance_ms(50)
        uros = actions.counters()["uros"]
        assert uros["node_errors"] == 5
        assert "RuntimeError at test_uros_node_errors.py" in uros["last_error"]
        assert node.stats.errors == 5
        # the board thread, its control loop and the node are all still running
        assert emu.board.executor.error is None and emu.board.executor.running
        assert actions.ground_truth()["safety"]["counters"]["ticks"] > ticks + 10
        assert node.running
        failures = [r for r in caplog.records if "micro-ROS node step failed" in r.getMessage()]
        assert len(failures) == 5
        assert all(SECRET not in r.getMessage() and r.exc_info is None for r in failures)
        assert SECRET not in str(uros)
    finally:
        client.close()
