"""``rig rom-server``: the ESP32-S3 ROM serial loader on a TCP port or a pty, backed by a
flash file, until SIGINT/SIGTERM.

A thin shell over :mod:`rig.rom`; knows nothing of the protocol itself.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

import click

from provisioning.identity import MacAddress
from rig.errors import UsageError, UserError
from rig.rom.chip import EfuseBlock
from rig.rom.flashfile import open_flash_file
from rig.rom.protocol import Event, RomLoader
from rig.rom.server import RomServer, esptool_stub_entries

log = logging.getLogger("rig.rom")


@click.command("rom-server")
@click.option(
    "--flash",
    "flash_path",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Flash image file; created (4 MB, erased, default partition table) if missing.",
)
@click.option("--mac", required=True, help="Base MAC burnt into the emulated eFuse.")
@click.option("--pty", "use_pty", is_flag=True, help="Serve on a pseudo-terminal, not TCP.")
@click.option("--port", default=0, show_default=True, help="TCP port (0 picks a free one).")
@click.option("--host", default="127.0.0.1", show_default=True, help="TCP address to bind.")
@click.option("-v", "--verbose", is_flag=True, help="Log every loader event to stderr.")
def rom_server(
    flash_path: Path, mac: str, use_pty: bool, port: int, host: str, verbose: bool
) -> None:
    """Serve the ESP32-S3 ROM download protocol so the unmodified esptool can flash FILE.

    Prints one JSON line {"rom": URL_OR_PTY, "mac": MAC} once listening.
    """
    board_mac = MacAddress.parse(mac)  # a bad MAC is a usage error (exit 2)
    mac_bytes = board_mac.octets
    if not 0 <= port <= 65535:
        raise UsageError(f"--port {port} is not a TCP port (0..65535)")
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        stream=sys.stderr,
        format="%(asctime)s %(name)s: %(message)s",
    )
    flash = open_flash_file(flash_path)
    stop = threading.Event()

    def on_event(event: Event) -> None:
        log.info("%s", event)

    def on_reset(event: Event) -> None:
        log.warning("board reboots into its firmware (%s)", event)
        flash.flush()

    try:
        stubs = esptool_stub_entries() or None
        loader = RomLoader(flash, EfuseBlock(mac_bytes), stub_entries=stubs)
        server = RomServer(
            loader,
            transport="pty" if use_pty else "tcp",
            host=host,
            port=port,
            on_event=on_event if verbose else None,
            on_reset=on_reset,
            on_disconnect=flash.flush,
        )
        try:
            url = server.start()
        except OSError as exc:
            raise UserError(
                f"cannot listen on {host}:{port}: {exc.strerror or exc}; pick another --port"
            ) from None

        def request_stop(signum: int, frame: FrameType | None) -> None:
            stop.set()

        previous = {
            sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)
        }
        try:
            print(json.dumps({"rom": url, "mac": str(board_mac)}), flush=True)
            while not stop.wait(0.5):
                if server.failure is not None:
                    raise UserError(f"ROM loader server failed: {server.failure}")
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            server.stop()
    finally:
        flash.close()

