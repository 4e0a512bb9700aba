"""Runs one emulated board as a process: ready line on stdout, logs on stderr, SIGINT/SIGTERM.

The library behind ``rig emulate`` (and in-process emulators for fast tests, see
:class:`InProcessEmulator`); it knows nothing of click or of how options are spelled.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
from types import FrameType
from typing import IO, TYPE_CHECKING, Any

from rig.emulator.api_ops import make_handlers
from rig.emulator.board import BoardService, EmulatedBoard, EmulatorError, EmulatorOptions
from rig.emulator.uros_service import default_services
from rig.emulator.wifi_service import WifiService

if TYPE_CHECKING:
    # the client side (links, DTLS client) is not loaded by `rig emulate` itself
    from rig.target import AttachedEmulator

log = logging.getLogger("rig.emulator")


def all_services() -> list[BoardService]:
    """Every service an emulated board runs by default (micro-ROS node, Wi-Fi + portal)."""
    return [*default_services(), WifiService()]


def run_emulator(
    options: EmulatorOptions,
    ready_out: IO[str] | None = None,
    services: list[BoardService] | None = None,
) -> int:
    """Boot, print the ready line, serve until SIGINT/SIGTERM; returns the exit status (0).

    Raises :class:`EmulatorError` (a UserError) when the board cannot start.
    """
    out = ready_out if ready_out is not None else sys.stdout
    stop = threading.Event()

    def request_stop(signum: int, frame: FrameType | None) -> None:
        log.warning("signal %s: shutting the emulated board down", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        board = EmulatedBoard(options, services=all_services() if services is None else services)
        board.start(make_handlers(board))
        try:
            out.write(json.dumps(board.ready()) + "\n")
            out.flush()
            while not stop.wait(0.2):
                failure = _failure(board)
                if failure is not None:
                    raise EmulatorError(f"the emulated board stopped: {failure}")
        finally:
            board.stop()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    log.warning("emulated board stopped; flash flushed to %s", options.state_dir)
    return 0


def _failure(board: EmulatedBoard) -> str | None:
    if board.executor.error is not None:
        return f"board thread: {board.executor.error!r}"
    if board.net is not None and board.net.error is not None:
        return f"network host: {board.net.error!r}"
    if board.rom is not None and board.rom.failure is not None:
        return f"ROM server: {board.rom.failure!r}"
    return None


class InProcessEmulator:
    """An emulated board in this process (no subprocess, no signals): for fast tests."""

    def __init__(
        self, options: EmulatorOptions, services: list[BoardService] | None = None
    ) -> None:
        self.board = EmulatedBoard(
            options, services=all_services() if services is None else services
        )

    def __enter__(self) -> InProcessEmulator:
        self.board.start(make_handlers(self.board))
        return self

    def __exit__(self, *exc: object) -> None:
        self.board.stop()

    @property
    def ready(self) -> dict[str, Any]:
        return self.board.ready()

    def target(self) -> AttachedEmulator:
        """The same Target API suites use for a spawned emulator (close it before exiting)."""
        from rig.target import AttachedEmulator, ReadyInfo

        return AttachedEmulator(ReadyInfo.parse(json.dumps(self.ready)))
