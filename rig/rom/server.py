"""Serves a :class:`~rig.rom.protocol.RomLoader` where esptool can reach it: a TCP port
(pyserial ``socket://127.0.0.1:PORT``) or a pseudo-terminal, from one background thread.

Owns sockets, the pty, the thread and callbacks; knows nothing of the protocol beyond
"bytes in, bytes and events out", and nothing of what a reset does to the rest of the board.

Memory per connection is bounded: output is taken from the loader only as the socket drains
(at most ``OUT_HIGH_WATER`` queued here) and no input is read while that much is waiting, so
a host that sends requests and never reads the answers is held back by TCP itself. A TCP
client that sends nothing for ``idle_timeout_s`` (30 s) is dropped like a host that went away.
"""

from __future__ import annotations

import contextlib
import errno
import importlib.metadata
import json
import logging
import os
import selectors
import socket
import threading
import time
import tty
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from rig.accept import GuardedListener
from rig.rom.protocol import Event, Reset, RomLoader, RunUserCode

log = logging.getLogger(__name__)

EventCallback = Callable[[Event], None]
Transport = Literal["tcp", "pty"]

_READ_CHUNK = 65536
# Output queued in the server at most; below the low mark more is taken from the loader.
OUT_HIGH_WATER = 256 * 1024
_OUT_PULL = 64 * 1024
# A TCP client that sends nothing for this long is dropped (the board leaves download mode).
IDLE_TIMEOUT_S = 30.0


def esptool_stub_entries(chip: str = "esp32s3") -> frozenset[int]:
    """Entry points of the flasher stubs shipped with the installed esptool (all versions).

    Lets the loader tell esptool's stub from other RAM code at MEM_END. Empty if esptool
    is not installed or ships no stub for ``chip`` (callers then accept any entry).
    """
    # Located through the distribution, not find_spec: next to a console script,
    # sys.path[0] is the venv's bin/ and "esptool" would resolve to its esptool.py shim.
    try:
        dist = importlib.metadata.distribution("esptool")
    except importlib.metadata.PackageNotFoundError:
        return frozenset()
    stub_dir = Path(str(dist.locate_file("esptool/targets/stub_flasher")))
    entries: set[int] = set()
    for path in stub_dir.glob(f"*/{chip}.json"):
        try:
            entry = json.loads(path.read_text())["entry"]
        except (OSError, ValueError, KeyError):
            continue
        if isinstance(entry, int):
            entries.add(entry)
    return frozenset(entries)


def is_reboot(event: Event) -> bool:
    """True for events after which the emulated board runs its firmware."""
    return isinstance(event, RunUserCode) or (isinstance(event, Reset) and event.boots_app)


class RomServer:
    """One serial line to one loader; clients come one after another, never at once.

    ``on_reset`` fires (on the server thread) when the board would reboot into its
    firmware: esptool's ``--after hard-reset`` / ``watchdog-reset`` register writes and
    ``--after soft-reset``'s run-user-code. ``on_event`` sees every event. ``lock`` (if
    given) is held while the loader touches the flash, for a board sharing the chip.
    """

    def __init__(
        self,
        loader: RomLoader,
        *,
        transport: Transport = "tcp",
        host: str = "127.0.0.1",
        port: int = 0,
        on_reset: EventCallback | None = None,
        on_event: EventCallback | None = None,
        on_disconnect: Callable[[], None] | None = None,
        lock: AbstractContextManager[Any] | None = None,
        idle_timeout_s: float | None = IDLE_TIMEOUT_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if transport not in ("tcp", "pty"):
            raise ValueError(f"transport must be 'tcp' or 'pty', not {transport!r}")
        self.loader = loader
        self.transport = transport
        self.host = host
        self.port = port
        self.on_reset = on_reset
        self.on_event = on_event
        self.on_disconnect = on_disconnect
        self._lock = lock if lock is not None else threading.Lock()
        self.idle_timeout_s = idle_timeout_s
        self._clock = clock
        self._last_rx = 0.0  # last traffic with the TCP client (either way)
        self._selector = selectors.DefaultSelector()
        self._wake_r, self._wake_w = os.pipe()
        self._listener: GuardedListener | None = None
        self._client: socket.socket | None = None
        self._master_fd: int | None = None
        self._slave_fd: int | None = None
        self._out = bytearray()
        self._thread: threading.Thread | None = None
        self._stopping = False
        self.url = ""
        self.connections = 0
        self.failure: BaseException | None = None  # the serving thread died of this
        self.client_errors: list[str] = []  # sessions dropped because the loader raised
        self.idle_drops = 0  # clients dropped for sending nothing for idle_timeout_s
        self.max_queued_bytes = 0  # high-water mark of output waiting for the socket

    # -- lifecycle ----------------------------------------------------------------

    def start(self) -> str:
        """Open the port, start serving; returns the pyserial URL or the pty path."""
        if self._thread is not None:
            raise RuntimeError("RomServer already started")
        if self.transport == "tcp":
            listener = socket.create_server((self.host, self.port), backlog=4)
            listener.setblocking(False)
            self._listener = GuardedListener(
                listener, self._selector, "accept", name="ROM loader", clock=self._clock
            )
            host, port = listener.getsockname()[:2]
            self.port = port
            self.url = f"socket://{host}:{port}"
        else:
            master, slave = os.openpty()
            # Raw and kept open by us: no echo, no line discipline, and no EIO on the master
            # between clients (esptool opens and closes the slave every run).
            tty.setraw(slave)
            os.set_blocking(master, False)
            self._master_fd, self._slave_fd = master, slave
            self.url = os.ttyname(slave)
            self._selector.register(master, selectors.EVENT_READ, "pty")
            self.connections = 1
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._serve, name="rom-server", daemon=True)
        self._thread.start()
        return self.url

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stopping = True
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._close_all()

    def __enter__(self) -> RomServer:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def _close_all(self) -> None:
        self._drop_client()
        if self._listener is not None:
            with contextlib.suppress(KeyError, ValueError):
                self._listener.close()
        self._listener = None
        for fd in (self._master_fd, self._slave_fd):
            if fd is not None:
                with contextlib.suppress(KeyError, ValueError):
                    self._selector.unregister(fd)
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master_fd = self._slave_fd = None
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(Exception):
            self._selector.close()

    # -- the loop -----------------------------------------------------------------

    @property
    def client_connected(self) -> bool:
        return self._client is not None

    @property
    def queued_bytes(self) -> int:
        """Output waiting here for the socket (the loader itself holds at most one chunk)."""
        return len(self._out)

    def _serve(self) -> None:
        try:
            while not self._stopping:
                timeout = 1.0 if self._listener is None else self._listener.timeout(1.0)
                for key, mask in self._selector.select(timeout=timeout):
                    if key.data == "wake":
                        return
                    if key.data == "accept":
                        self._accept()
                    elif key.data in ("client", "pty"):
                        if mask & selectors.EVENT_READ:
                            self._readable()
                        if mask & selectors.EVENT_WRITE:
                            self._writable()
                if self._listener is not None:
                    self._listener.tick()
                self._check_idle()
        except BaseException as exc:  # keep the reason; the owner decides what to do
            self.failure = exc
            log.exception("ROM loader server stopped")

    def _check_idle(self) -> None:
        if self._client is None or self.idle_timeout_s is None:
            return
        if self._clock() - self._last_rx >= self.idle_timeout_s:
            self.idle_drops += 1
            log.warning(
                "ROM loader: no traffic for %.0f s; dropping the client (the board leaves "
                "download mode)", self.idle_timeout_s,
            )
            self._drop_client()

    def _accept(self) -> None:
        assert self._listener is not None
        client = self._listener.accept()
        if client is None:
            return
        client.setblocking(False)
        # Request/response traffic: Nagle plus delayed ACKs would add ~40 ms per command.
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._client = client
        self.connections += 1
        self._out.clear()
        self._last_rx = self._clock()
        with self._lock:
            self.loader.connection_made()
        # One client at a time, like a serial port: later connections wait in the backlog.
        self._listener.enabled = False
        self._selector.register(client, selectors.EVENT_READ, "client")

    def _drop_client(self) -> None:
        client = self._client
        if client is None:
            return
        self._client = None
        with contextlib.suppress(KeyError, ValueError):
            self._selector.unregister(client)
        client.close()
        self._out.clear()
        with self._lock:
            self.loader.connection_lost()  # forget a half-read frame and any read stream
        if self._listener is not None and not self._stopping:
            self._listener.enabled = True
        if self.on_disconnect is not None:
            self.on_disconnect()

    def _read_bytes(self) -> bytes | None:
        """Bytes that arrived; b"" if none yet; None when the client went away."""
        try:
            if self._client is not None:
                data = self._client.recv(_READ_CHUNK)
                return data if data else None
            assert self._master_fd is not None
            return os.read(self._master_fd, _READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            if self._client is None and exc.errno == errno.EIO:
                return b""  # pty with no other opener: nothing to read
            return None

    def _readable(self) -> None:
        data = self._read_bytes()
        if data is None:
            self._drop_client()
            return
        if not data:
            return
        self._last_rx = self._clock()
        try:
            with self._lock:
                events = self.loader.receive_data(data)
        except Exception as exc:
            # A loader bug must cost one client its session, not the board its ROM port.
            log.exception("ROM loader failed on received data; dropping the session")
            self.client_errors.append(f"{type(exc).__name__}: {exc}")
            with self._lock:
                self.loader.connection_made()
            if self._client is not None:
                self._drop_client()
            return
        self._writable()
        for event in events:
            self._dispatch(event)

    def _dispatch(self, event: Event) -> None:
        if self.on_event is not None:
            self.on_event(event)
        if is_reboot(event) and self.on_reset is not None:
            self.on_reset(event)

    def _pull(self) -> None:
        """Take output from the loader while little is queued (backpressure: a read stream
        is produced only as fast as the socket drains)."""
        if len(self._out) >= _OUT_PULL:
            return
        with self._lock:
            self._out += self.loader.data_to_send(_OUT_PULL)
        self.max_queued_bytes = max(self.max_queued_bytes, len(self._out))

    def _writable(self) -> None:
        self._pull()
        if self._out:
            try:
                if self._client is not None:
                    sent = self._client.send(self._out)
                else:
                    assert self._master_fd is not None
                    sent = os.write(self._master_fd, self._out)
                del self._out[:sent]
                if sent:
                    self._last_rx = self._clock()  # the host is reading: not idle
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                if self._client is not None:
                    self._drop_client()
                    return
                self._out.clear()
        fileobj: socket.socket | int | None = (
            self._client if self._client is not None else self._master_fd
        )
        if fileobj is None:
            return
        with self._lock:
            more = self.loader.has_output
        pending = bool(self._out) or more
        # No input is read while output waits: a host that asks without reading stalls
        # itself (TCP flow control), not the server's memory.
        reading = len(self._out) < OUT_HIGH_WATER and not more
        if self._client is None:
            reading = True  # a pty has no flow control to lean on; its input is tiny
        want = (selectors.EVENT_READ if reading else 0) | (
            selectors.EVENT_WRITE if pending else 0
        )
        if want == 0:
            want = selectors.EVENT_READ
        key = self._selector.get_key(fileobj)
        if key.events != want:
            self._selector.modify(fileobj, want, key.data)
