"""``rig companion``: the micro-ROS agent on the board's UART plus a rosbridge v2.0 server.

A thin shell over :class:`rig.companion.server.Companion`; one JSON ready line on stdout,
exit 0 on SIGINT/SIGTERM.
"""

from __future__ import annotations

import asyncio
import json
import signal
import sys
from pathlib import Path

import click

from rig.companion.server import DEFAULT_PORT, Companion
from rig.errors import UsageError
from rig.uros.agent import DEFAULT_BAUD, BackgroundAgent, SerialAgent


def read_auth_secret(path: Path | None) -> str | None:
    """The rosauth shared secret from a file only its owner can read (never an argument:
    argv is visible to every user)."""
    if path is None:
        return None
    try:
        mode = path.stat().st_mode
        if mode & 0o077:
            raise UsageError(f"{path} is readable by other users; chmod 600 it")
        secret = path.read_text().strip()
    except OSError as exc:
        raise UsageError(f"cannot read the auth secret file {path}: {exc.strerror}") from None
    if not secret:
        raise UsageError(f"{path} is empty; it holds the rosauth shared secret")
    return secret


@click.command("companion")
@click.option("--uart", required=True, help="The board's micro-ROS UART (/dev/ttyUSB0, or "
              "the emulator's \"uart\" pty).")
@click.option("--baud", type=int, default=DEFAULT_BAUD, show_default=True)
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address the rosbridge server listens on (0.0.0.0 for the robot's LAN).")
@click.option("--port", type=click.IntRange(0, 65535), default=DEFAULT_PORT,
              show_default=True, help="rosbridge WebSocket port (0: a free one).")
@click.option("--auth-secret-file", type=click.Path(dir_okay=False, path_type=Path),
              help="Require rosbridge's auth op (rosauth MAC) with the secret in this 0600 "
              "file; off by default, as on the robot.")
@click.option("--node-name", default="esp32_node", show_default=True,
              help="The board's node name, as /rosapi/nodes lists it.")
def companion(uart: str, baud: int, host: str, port: int, auth_secret_file: Path | None,
              node_name: str) -> None:
    """Serve the board's micro-ROS graph to rosbridge clients (roslibjs, roslibpy).

    Prints one JSON ready line ({"rosbridge": "ws://H:PORT", "uart": ...}); stop it with
    Ctrl-C or SIGTERM (exit 0).
    """
    secret = read_auth_secret(auth_secret_file)
    background = BackgroundAgent(SerialAgent(uart, baud)).start()
    server = Companion(background, host, port, auth_secret=secret,
                       node_names=("/" + node_name.lstrip("/"),))

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)

        def ready(url: str) -> None:
            print(json.dumps({"rosbridge": url, "uart": uart, "uart_baud": baud,
                              "auth": secret is not None}), flush=True)

        await server.serve(stop, ready)

    try:
        asyncio.run(main())
    except OSError as exc:
        raise UsageError(f"cannot listen on {host}:{port}: {exc.strerror}") from None
    finally:
        background.stop()
    print("companion stopped", file=sys.stderr)
