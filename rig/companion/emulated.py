"""``rig emulate --companion``: the companion as a service of the emulated board, on its UART.

The companion's agent opens the board's ``uart`` pty like any agent would (so no other
agent, ``rig uros`` or the console's own, can share that UART while it runs).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from rig.companion.server import CompanionThread

if TYPE_CHECKING:
    from firmware_ref.firmware import Firmware
    from rig.emulator.board import EmulatedBoard


class CompanionService:
    """A BoardService that starts a :class:`CompanionThread` once the board is up."""

    name = "companion"

    def __init__(self, host: str = "127.0.0.1", port: int = 0,
                 auth_secret: str | None = None) -> None:
        self.host = host
        self.port = port
        self.auth_secret = auth_secret
        self.thread: CompanionThread | None = None

    def start(self, board: EmulatedBoard) -> Mapping[str, Any]:
        assert board.uart is not None
        node = board.ready().get("uros_node") or "esp32_node"
        self.thread = CompanionThread(board.uart.path, board.uart.baud, self.host, self.port,
                                      auth_secret=self.auth_secret,
                                      node_names=("/" + str(node).lstrip("/"),))
        return {"rosbridge": self.thread.start()}

    def on_boot(self, firmware: Firmware) -> None:
        pass

    def stop(self) -> None:
        if self.thread is not None:
            self.thread.stop()
            self.thread = None
