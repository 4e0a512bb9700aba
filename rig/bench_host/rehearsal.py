"""``rig emulate --as-board``: the dress rehearsal of a real bench.

An emulated board whose full bench API is switched off; in its place a bench host with exactly
the ops a real one has, driven through the same :class:`~rig.faultboard.FaultBoard` code,
whose I2C goes through :class:`~rig.sim.smbus_transport.SimSMBus` (on the board thread) to the
simulated fault and instrument board wired to the emulated board's signals. The ready line
drops ``control`` (no emulator bench API) and adds ``bench_host`` and ``board_target``, which
names the two firmware images the rehearsal's bench holds (``robot.bin``, ``robot-plain.bin``
in the state directory).
"""

from __future__ import annotations

import json
import logging
import os
import queue
import signal
import sys
import threading
from types import FrameType
from typing import IO, Any

from rig.bench_host.ops import BenchHostOps
from rig.emulator.board import BoardService, EmulatedBoard, EmulatorError, EmulatorOptions
from rig.emulator.state_dir import FILE_MODE
from rig.faultboard import FaultBoard
from rig.firmware_image import build_app_image, parse_app_image
from rig.sim.bench_board import SimBenchBoard
from rig.target import format_board_spec

log = logging.getLogger("rig.emulator")
# how long one simulated I2C transfer may wait for a busy board thread before it is ETIMEDOUT
TRANSFER_TIMEOUT_S = 30.0
SUPPLY_JOIN_S = 60.0


class BoardRehearsal:
    """An emulated board behind a simulated bench: start, ready line, stop."""

    def __init__(self, options: EmulatorOptions, services: list[BoardService] | None = None
                 ) -> None:
        if options.clock != "real":
            raise EmulatorError("--as-board runs on the wall clock, as a real bench does; "
                                "drop --clock stepped")
        self.board = EmulatedBoard(options, services=services)
        self.images = self._write_images()
        self.bench = SimBenchBoard(self.board.sim, on_supply=self._supply_switched)
        self.faultboard: FaultBoard | None = None
        self._supply_events: queue.Queue[bool | None] = queue.Queue()
        self._supply_thread = threading.Thread(target=self._supply_worker,
                                               name="bench-supply", daemon=True)

    def _write_images(self) -> dict[str, str]:
        """The bench's two firmware builds, as files in the state directory: the production
        image the board was flashed with, and the same options with plaintext control on
        (the board_target names them, so the plaintext tests can flash one and restore)."""
        board = self.board
        production = board.options.app_image or build_app_image(board.options.config)
        plain = build_app_image(parse_app_image(production).config.replace(
            allow_plaintext_ctrl=True))
        paths: dict[str, str] = {}
        for key, name, data in (("plain_image", "robot-plain.bin", plain),
                                ("prod_image", "robot.bin", production)):
            path = board.state.path / name
            tmp = path.with_name(f".{name}.tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
            paths[key] = str(path)
        return paths

    def _supply_switched(self, on: bool) -> None:
        # runs on the board thread, inside the fault board's I2C write: the relay switches
        # there, the board dies or boots on its own (as a real DUT does, after the write)
        self._supply_events.put(on)

    def _supply_worker(self) -> None:
        while (on := self._supply_events.get()) is not None:
            try:
                if on:
                    self.board.power_on()
                else:
                    self.board.power_off()
            except Exception:  # logged with its traceback: a failed boot must show
                log.exception("the emulated board failed to switch its supply %s",
                              "on" if on else "off")

    def start(self) -> BoardRehearsal:
        board = self.board
        board.start({})
        self._supply_thread.start()
        try:
            self.faultboard = FaultBoard(self.bench.smbus(
                run=lambda fn: board.executor.call(fn, TRANSFER_TIMEOUT_S)))
            assert board.api is not None
            # exactly the bench host's ops: the Wi-Fi service's simulated-radio ops are gone too
            board.api.dispatcher.handlers = BenchHostOps(self.faultboard).handlers()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        self._supply_events.put(None)
        if self._supply_thread.is_alive():
            self._supply_thread.join(SUPPLY_JOIN_S)
        self.board.stop()

    def ready(self) -> dict[str, Any]:
        board = self.board
        body = board.ready()
        assert board.api is not None
        bench = board.api.address
        body["control"] = None  # no emulator bench API: a board has none
        body["bench_host"] = bench
        body["as_board"] = True
        body["board_target"] = format_board_spec({
            "uart": body["uart"], "rom": body["rom"], "host": body["host"],
            "dtls_port": body["dtls_port"], "command_port": body["command_port"],
            "telemetry_port": body["telemetry_port"], "bench": bench, "mac": body["mac"],
            "hooks": board.config.test_hooks,
            **self.images,
        })
        return body

    def __enter__(self) -> BoardRehearsal:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def run_as_board(options: EmulatorOptions, services: list[BoardService] | None = None,
                 ready_out: IO[str] | None = None) -> int:
    """Like :func:`rig.emulator.process.run_emulator`, behind a simulated bench host."""
    stop = threading.Event()

    def request_stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        rehearsal = BoardRehearsal(options, services).start()
        try:
            out = ready_out if ready_out is not None else sys.stdout
            out.write(json.dumps(rehearsal.ready()) + "\n")
            out.flush()
            while not stop.wait(0.2):
                error = rehearsal.board.executor.error
                if error is not None:
                    raise EmulatorError(f"the emulated board stopped: board thread: {error!r}")
        finally:
            rehearsal.stop()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    log.warning("emulated board (as a board) stopped; flash flushed to %s", options.state_dir)
    return 0
