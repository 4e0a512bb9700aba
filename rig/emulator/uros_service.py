"""Attaches the firmware's micro-ROS node to the emulated board's UART pty, boot after boot.

A BoardService: it builds a fresh UrosNode (new random client key, as a rebooted ESP32) on
every boot and feeds it the pty's bytes on the board thread; the protocol is the node's.
"""

from __future__ import annotations

import logging
import os
import threading
import traceback
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from firmware_ref.firmware import Firmware
from firmware_ref.uros.node import NODE_NAME, UrosConfig, UrosNode
from firmware_ref.uros.transport import CallbackUart

if TYPE_CHECKING:
    from rig.emulator.board import BoardService, EmulatedBoard

log = logging.getLogger("rig.emulator.uros")


def describe_failure(exc: BaseException) -> str:
    """Where the node failed and with what type of exception, never the message: a message
    may quote a sample or a setting, the type and place say enough to find the bug."""
    frames = traceback.extract_tb(exc.__traceback__)
    if not frames:
        return type(exc).__name__
    last = frames[-1]
    return f"{type(exc).__name__} at {os.path.basename(last.filename)}:{last.lineno} in {last.name}"


def random_client_key() -> bytes:
    """A non-zero 4-byte XRCE client key (micro-ROS picks a random one at every boot)."""
    while True:
        key = os.urandom(4)
        if key != b"\x00\x00\x00\x00":
            return key


class UrosService:
    """The micro-ROS node on the emulated board's ``uart`` pty."""

    name = "uros"

    def __init__(
        self,
        config: UrosConfig | None = None,
        key_source: Callable[[], bytes] = random_client_key,
    ) -> None:
        self.config = config or UrosConfig()
        self.key_source = key_source
        self.node: UrosNode | None = None
        self.boots = 0
        self.tx_bytes = 0  # every byte any node of this board wrote to the pty
        self.node_errors = 0  # node steps abandoned on an exception, every boot together
        self.last_error: str | None = None
        self._board: EmulatedBoard | None = None
        self._lock = threading.Lock()

    def start(self, board: EmulatedBoard) -> Mapping[str, Any]:
        self._board = board
        board.uart_rx_handlers.append(self._received)
        return {"uros_node": self.config.node_name or NODE_NAME}

    def on_boot(self, firmware: Firmware) -> None:
        board = self._board
        if board is None:
            # EmulatedBoard's first boot runs before the services start; start() is followed
            # by another on_boot with the same firmware, which builds the node
            return
        with self._lock:
            if self.node is not None:
                self.node.stop()
            self.boots += 1
            node = UrosNode(
                firmware,
                board.scheduler,
                CallbackUart(self._write, self._tx_pending),
                self.key_source(),
                self.config,
                on_error=self._node_failed,
            )
            node.start()
            self.node = node

    def _node_failed(self, where: str, exc: Exception) -> None:
        # runs on the board thread, inside the node's guarded step
        self.node_errors += 1
        self.last_error = f"{where}: {describe_failure(exc)}"
        log.error(
            "micro-ROS node step failed (%d so far), the board goes on: %s",
            self.node_errors,
            self.last_error,
        )

    def session_summary(self) -> dict[str, Any]:
        """The node's XRCE session as the bench sees it (no keys): login state, whether every
        entity is created, and how often it logged in and lost the agent this boot; sample
        chains too long for its input history that it dropped; failed node steps (every
        boot) and the last failure's type and place."""
        node = self.node
        errors = {"node_errors": self.node_errors, "last_error": self.last_error}
        if node is None:
            return {
                "session": "none",
                "ready": False,
                "logins": 0,
                "lost": 0,
                "boots": 0,
                "discarded_chains": 0,
                **errors,
            }
        return {
            "session": node.session.state.name.lower(),
            "ready": node.ready,
            "logins": node.stats.sessions,
            "lost": node.stats.sessions_lost,
            "boots": self.boots,
            # FRAGMENT chains too long for the node's input history, dropped since its login
            "discarded_chains": node.session.counters()["discarded_chains"],
            **errors,
        }

    def _received(self, data: bytes) -> None:
        # runs on the board thread (EmulatedBoard._uart_received posts it there)
        node = self.node
        if node is not None:
            node.receive_data(data)

    def _write(self, data: bytes) -> None:
        board = self._board
        if board is not None and board.uart is not None:
            self.tx_bytes += len(data)
            board.uart_write(data)

    def _tx_pending(self) -> int | None:
        """Bytes the nodes wrote that the pty has not put on the wire yet: what the ESP32's
        UART driver reports as the used part of its TX ring buffer."""
        board = self._board
        uart = board.uart if board is not None else None
        if uart is None:
            return None
        c = uart.counters
        # bytes_dropped counts both directions, so under drop faults this reads low and
        # the node falls back on its own model of the wire; it never reads high
        left = self.tx_bytes - (c.bytes_to_host + c.bytes_discarded_no_reader)
        return max(0, left - c.bytes_dropped)

    def stop(self) -> None:
        with self._lock:
            if self.node is not None:
                self.node.stop()
        if self._board is not None and self._received in self._board.uart_rx_handlers:
            self._board.uart_rx_handlers.remove(self._received)


def default_services() -> list[BoardService]:
    """What ``rig emulate`` attaches to every emulated board: the micro-ROS node."""
    return [UrosService()]
