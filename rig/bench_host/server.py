"""Runs a bench host: the bench API server (rig.emulator.bench_api's machinery) over the bench
host ops, a ready line on stdout, until SIGINT/SIGTERM; then every fault output released.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from types import FrameType
from typing import IO, Any

from rig.bench_host.ops import BenchHostOps
from rig.emulator.bench_api import PROTOCOL_VERSION, BenchApiServer, Dispatcher
from rig.errors import UserError
from rig.faultboard import FaultBoard


class BenchHostError(UserError):
    """The bench host could not start (bus, port)."""


class BenchHost:
    """The bench API served from one fault and instrument board."""

    def __init__(self, board: FaultBoard, host: str = "127.0.0.1", port: int = 0) -> None:
        self.board = board
        self.ops = BenchHostOps(board)
        try:
            self.server = BenchApiServer(Dispatcher(self.ops.handlers()), host, port)
        except OSError as exc:
            raise BenchHostError(
                f"cannot listen for the bench API on {host}:{port}: {exc.strerror or exc}"
            ) from None

    @property
    def address(self) -> str:
        return self.server.address

    def start(self) -> BenchHost:
        self.server.start()
        return self

    def stop(self) -> None:
        self.server.stop()

    def ready(self) -> dict[str, Any]:
        return {"bench_host": self.address, "protocol": PROTOCOL_VERSION, "clock": "real",
                "ops": self.ops.served_ops}


def run_bench_host(board: FaultBoard, host: str, port: int, extra: dict[str, Any],
                   out: IO[str] | None = None) -> int:
    """Serve until SIGINT/SIGTERM; releases every output and closes the bus at the end."""
    stop = threading.Event()

    def request_stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        bench = BenchHost(board, host, port).start()
        try:
            stream = out if out is not None else sys.stdout
            stream.write(json.dumps({**bench.ready(), **extra}) + "\n")
            stream.flush()
            stop.wait()
        finally:
            bench.stop()
    finally:
        board.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
