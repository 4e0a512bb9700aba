"""The ``socket://`` port provisioning gives esptool counts the bytes queued, so esptool's
SLIP reader takes a reply in a few reads instead of one per byte."""

from __future__ import annotations

import socket
import time

import serial

from provisioning.flasher import _SocketPort


def test_socket_port_in_waiting_counts_every_queued_byte() -> None:
    with socket.create_server(("127.0.0.1", 0)) as listener:
        port_no = listener.getsockname()[1]
        port = serial.serial_for_url(f"socket://127.0.0.1:{port_no}", timeout=5)
        port.__class__ = _SocketPort
        try:
            peer, _ = listener.accept()
            with peer:
                peer.sendall(b"\xc0" + bytes(range(200)) + b"\xc0")
                deadline = time.monotonic() + 30  # generous: a busy machine may be slow
                while port.in_waiting < 202 and time.monotonic() < deadline:
                    time.sleep(0.01)
                assert port.in_waiting == 202
                assert port.read(port.in_waiting) == b"\xc0" + bytes(range(200)) + b"\xc0"
                assert port.in_waiting == 0
        finally:
            port.close()
