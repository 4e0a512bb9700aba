"""The demo lab's ROM port as a serial device: a pseudo-terminal in front of the emulator's
ROM loader socket, so labgrid's exporter serves it through ser2net as RFC 2217 like the UART.

ser2net's RFC 2217 front needs a serial device behind it (on a TCP back end it cannot set a
baud rate, and pyserial's RFC 2217 client then refuses the port). A pty is one, with one gap:
it has no modem lines, so the DTR/RTS a client sends (esptool's ``--before default-reset``)
reach nothing. What a reset would do is done by the line's use instead: the first byte a
client sends opens the loader socket (the emulated board enters download mode, as it does on
any ROM-port connection), and the client going away (ser2net closes the pty: hang-up) closes
it (the board boots its firmware, as after the operator's EN press). An idle client is
dropped by the emulator's own ROM idle timeout.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import socket
import threading
import tty

_CHUNK = 65536
_POLL_S = 0.05


class RomLine:
    """One pty <-> one TCP ROM loader, served from a daemon thread until :meth:`stop`."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        # closed at once: with no slave open the master reads as hung up, and that is how a
        # client going away is seen
        os.close(slave)
        os.set_blocking(master, False)  # a client that stops reading never blocks the thread
        self._master = master
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=f"rom-line {self.path}",
                                        daemon=True)
        self.sessions = 0  # loader connections opened (tests and logs)

    def start(self) -> RomLine:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._disconnect()
        with contextlib.suppress(OSError):
            os.close(self._master)

    def _disconnect(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None

    def _serve(self) -> None:
        poller = select.poll()
        poller.register(self._master, select.POLLIN)
        while not self._stop.is_set():
            events = dict(poller.poll(_POLL_S * 1000))
            flags = events.get(self._master, 0)
            if flags & select.POLLHUP and not flags & select.POLLIN:
                # nobody holds the pty (ser2net closed it): the client went away
                if self._sock is not None:
                    poller.unregister(self._sock)
                    self._disconnect()
                self._stop.wait(_POLL_S)  # a hung-up master polls ready at once
                continue
            if flags & select.POLLIN:
                try:
                    data = os.read(self._master, _CHUNK)
                except BlockingIOError:
                    data = b""
                except OSError as exc:
                    if exc.errno != errno.EIO:
                        raise
                    continue
                if data and not self._send(data, poller):
                    continue
            if self._sock is not None and self._sock.fileno() in events:
                try:
                    reply = self._sock.recv(_CHUNK)
                except OSError:
                    reply = b""
                if not reply:  # the emulator dropped us (idle timeout): next byte reconnects
                    poller.unregister(self._sock)
                    self._disconnect()
                    continue
                self._write_all(reply)

    def _send(self, data: bytes, poller: select.poll) -> bool:
        if self._sock is None:
            try:
                self._sock = socket.create_connection((self.host, self.port), timeout=5.0)
            except OSError:
                return False  # the bytes are lost, as on a board that is not there
            self._sock.settimeout(5.0)
            poller.register(self._sock, select.POLLIN)
            self.sessions += 1
        try:
            self._sock.sendall(data)
        except OSError:
            poller.unregister(self._sock)
            self._disconnect()
            return False
        return True

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view and not self._stop.is_set():
            try:
                view = view[os.write(self._master, view):]
            except BlockingIOError:
                self._stop.wait(0.001)
            except OSError:
                return  # hung up mid-reply: the client is gone
