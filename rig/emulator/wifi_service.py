"""Attaches the firmware's Wi-Fi task to the emulated board: the simulated radio around it, the
captive portal on a loopback TCP port and its DNS responder on a loopback UDP port.

A BoardService: a fresh WifiManager per boot (it lives and dies with the Firmware); the
sockets' threads post every request to the board thread. The protocols are firmware_ref's.
"""

from __future__ import annotations

import contextlib
import logging
import selectors
import socket
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from firmware_ref.firmware import Firmware
from firmware_ref.wifi import BuildTimeWifi, WifiManager
from firmware_ref.wifi.manager import portal_busy_reason
from firmware_ref.wifi.portal import (
    HttpParseError,
    HttpRequest,
    HttpRequestParser,
    HttpResponse,
    error_response,
)
from rig.accept import GuardedListener
from rig.emulator.bench_api import BenchApiError
from rig.sim.radio import RadioConfigError, SimAccessPoint, SimRadio

if TYPE_CHECKING:
    from rig.emulator.board import EmulatedBoard

log = logging.getLogger("rig.emulator.wifi")
_firmware_wifi_log = logging.getLogger("firmware.wifi")


def _firmware_log(level: str, line: str) -> None:
    """The firmware's Wi-Fi ESP_LOGx lines, into the emulator's log as before."""
    _firmware_wifi_log.log(logging.WARNING if level == "W" else logging.INFO, line)

MAX_CONNECTIONS = 64  # lwIP's default pool is far smaller; more than this is refused at once
IDLE_TIMEOUT_S = 10.0  # a connection that has not sent a whole request by then gets a 408


@dataclass
class _Conn:
    sock: socket.socket
    parser: HttpRequestParser
    since: float
    out: bytes = b""
    closing: bool = False


class WifiService:
    """The Wi-Fi side of ``rig emulate``; ready-line keys ``portal`` (URL), ``dns``
    (HOST:PORT) and ``ap_ssid``; bench API ops ``wifi_status``, ``wifi_aps``, ``wifi_ap_set``,
    ``wifi_ap_remove``."""

    name = "wifi"

    def __init__(
        self,
        radio: SimRadio | None = None,
        build: BuildTimeWifi | None = None,
        portal_port: int = 0,
        dns_port: int = 0,
    ) -> None:
        self.radio = radio or SimRadio()
        self.build = build or BuildTimeWifi()
        self.portal_port = portal_port
        self.dns_port = dns_port
        self.manager: WifiManager | None = None
        self.boots = 0
        self.http_served = 0
        self.http_refused = 0
        self.errors = 0
        self.first_error: Exception | None = None
        self._board: EmulatedBoard | None = None
        self._stop = threading.Event()
        self._listener: socket.socket | None = None
        self._dns: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._portal_host = ""
        self._guard: GuardedListener

    @classmethod
    def from_files(
        cls, radio_file: Path | None, sdkconfig: Mapping[str, object] | None, seed: int = 0
    ) -> WifiService:
        """The service ``rig emulate`` attaches: ``--wifi-aps FILE`` and the sdkconfig's
        CONFIG_WIFI_SSID / CONFIG_WIFI_PASSWORD."""
        radio = SimRadio.from_file(radio_file, seed) if radio_file else SimRadio(seed=seed)
        return cls(radio, BuildTimeWifi.from_sdkconfig(sdkconfig or {}))

    # -- BoardService ------------------------------------------------------------------------
    def start(self, board: EmulatedBoard) -> Mapping[str, Any]:
        host = board.options.host
        self._listener = socket.create_server((host, self.portal_port))
        self._listener.setblocking(False)
        self._dns = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._dns.bind((host, self.dns_port))
        self._dns.settimeout(0.1)
        port = self._listener.getsockname()[1]
        self._portal_host = f"{host}:{port}"
        self._board = board
        if board.api is not None:
            board.api.dispatcher.handlers.update(self._api_ops())
        for target, name in ((self._serve_http, "wifi-portal"), (self._serve_dns, "wifi-dns")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        mac = board.mac.octets
        return {
            "portal": f"http://{self._portal_host}/",
            "dns": f"{host}:{self._dns.getsockname()[1]}",
            "ap_ssid": WifiManager.ap_ssid_of(mac),
        }

    def on_boot(self, firmware: Firmware) -> None:
        board = self._board
        if board is None:
            return  # the first boot precedes start(); start() is followed by on_boot again
        if firmware.wifi is not None:
            return
        self.boots += 1
        manager = WifiManager(
            board.scheduler,
            self.radio,
            board.store,
            board.mac.octets,
            self.build,
            restart=self._restart,
            portal_host=self._portal_host,
            dns_address=board.options.host,
            busy=lambda: self._busy(firmware),
            log=_firmware_log,
        )
        firmware.attach_wifi(manager)
        manager.boot(board.settings)
        self.manager = manager

    def _busy(self, firmware: Firmware) -> str | None:
        # runs on the board thread (portal requests are posted there)
        board = self._board
        stack = None if board is None or board.net is None else board.net.stack
        holder = "" if stack is None else stack.authority.holder_identity()
        return portal_busy_reason(firmware.core.status().motors_stopped, holder)

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(5)
        for sock in (self._listener, self._dns):
            if sock is not None:
                sock.close()

    # -- the board side (runs on the board thread) ----------------------------------------------
    def _restart(self) -> None:
        board = self._board
        if board is not None:
            board.power_cycle()

    def _on_board_http(self, request: HttpRequest) -> HttpResponse | None:
        firmware = None if self._board is None else self._board.firmware
        manager = None if firmware is None else firmware.wifi
        return None if manager is None else manager.http_request(request)

    def _on_board_dns(self, data: bytes) -> bytes | None:
        firmware = None if self._board is None else self._board.firmware
        manager = None if firmware is None else firmware.wifi
        return None if manager is None else manager.dns_datagram(data)

    def _call(self, fn: Any) -> Any:
        """``fn`` on the board thread; None when the board is gone or ``fn`` failed, so no
        socket thread ever dies of a board-side problem (the first failure is kept)."""
        board = self._board
        if board is None or not board.executor.running:
            return None
        try:
            return board.executor.call(fn, timeout_s=10.0)
        except Exception as exc:
            self.errors += 1
            if self.first_error is None:
                self.first_error = exc
                log.exception("wifi service: a board-side call failed")
            return None

    # -- the HTTP server thread ----------------------------------------------------------------
    def _serve_http(self) -> None:
        assert self._listener is not None
        selector = selectors.DefaultSelector()
        # accept() without a free descriptor backs off instead of spinning or dying
        self._guard = GuardedListener(self._listener, selector, None, name="captive portal")
        conns: dict[socket.socket, _Conn] = {}
        try:
            while not self._stop.is_set():
                self._guard.tick()
                for key, events in selector.select(timeout=self._guard.timeout(0.1)):
                    if key.data is None:
                        self._accept(selector, conns)
                    else:
                        try:
                            self._service(selector, conns, key.data, events)
                        except Exception:  # one client's trouble must not end the portal
                            self.errors += 1
                            log.exception("captive portal: a connection failed")
                            with contextlib.suppress(Exception):
                                self._close(selector, conns, key.data)
                now = time.monotonic()
                for conn in list(conns.values()):
                    if not conn.closing and now - conn.since > IDLE_TIMEOUT_S:
                        self._answer(selector, conn, error_response(408, "request too slow"))
        finally:
            for conn in conns.values():
                conn.sock.close()
            selector.close()

    def _accept(self, selector: selectors.BaseSelector, conns: dict[socket.socket, _Conn]) -> None:
        sock = self._guard.accept()
        if sock is None:
            return
        if len(conns) >= MAX_CONNECTIONS:
            self.http_refused += 1
            sock.close()
            return
        sock.setblocking(False)
        conn = _Conn(sock, HttpRequestParser(), time.monotonic())
        conns[sock] = conn
        selector.register(sock, selectors.EVENT_READ, conn)

    def _close(
        self, selector: selectors.BaseSelector, conns: dict[socket.socket, _Conn], conn: _Conn
    ) -> None:
        selector.unregister(conn.sock)
        conns.pop(conn.sock, None)
        conn.sock.close()

    def _answer(
        self,
        selector: selectors.BaseSelector,
        conn: _Conn,
        resp: HttpResponse,
        head_only: bool = False,
    ) -> None:
        conn.out = resp.to_bytes(head_only)
        conn.closing = True
        selector.modify(conn.sock, selectors.EVENT_WRITE, conn)

    def _service(
        self,
        selector: selectors.BaseSelector,
        conns: dict[socket.socket, _Conn],
        conn: _Conn,
        events: int,
    ) -> None:
        if events & selectors.EVENT_WRITE:
            try:
                sent = conn.sock.send(conn.out)
            except OSError:
                self._close(selector, conns, conn)
                return
            conn.out = conn.out[sent:]
            if not conn.out:
                with contextlib.suppress(OSError):
                    conn.sock.shutdown(socket.SHUT_WR)
                self._close(selector, conns, conn)
            return
        try:
            data = conn.sock.recv(4096)
        except OSError:
            data = b""
        if not data:
            self._close(selector, conns, conn)
            return
        if conn.closing:
            return
        try:
            conn.parser.receive_data(data)
            request = conn.parser.next_event()
        except HttpParseError as exc:
            self._answer(selector, conn, error_response(exc.status, str(exc)))
            return
        if request is None:
            return
        response = self._call(lambda: self._on_board_http(request))
        if response is None:
            # the access point is down (station mode, rebooting): nobody can reach the portal
            self.http_refused += 1
            self._close(selector, conns, conn)
            return
        self.http_served += 1
        self._answer(selector, conn, response, head_only=request.method == "HEAD")

    # -- the DNS thread --------------------------------------------------------------------------
    def _serve_dns(self) -> None:
        assert self._dns is not None
        while not self._stop.is_set():
            try:
                data, addr = self._dns.recvfrom(2048)
            except (TimeoutError, BlockingIOError, InterruptedError):
                continue
            except OSError:
                # ENOBUFS/ENOMEM, an ICMP error queued by an earlier send...: not the
                # socket's end; only stop() ends the responder
                if self._dns.fileno() < 0:
                    return
                self._stop.wait(0.05)
                continue
            reply = self._call(lambda d=data: self._on_board_dns(d))
            if reply is not None:
                with contextlib.suppress(OSError):
                    self._dns.sendto(reply, addr)

    # -- bench API ---------------------------------------------------------------------------
    def _api_ops(self) -> dict[str, Any]:
        def status(args: dict[str, Any]) -> dict[str, Any]:
            def read() -> dict[str, Any]:
                firmware = None if self._board is None else self._board.firmware
                if firmware is None or firmware.wifi is None:
                    return {"state": "OFF"}
                s = firmware.wifi.status()
                return {
                    "state": s.state.value,
                    "ssid": s.ssid,
                    "rssi_dbm": s.rssi_dbm,
                    "source": None if s.source is None else s.source.value,
                    "failure": s.failure.value,
                    "ap_ssid": s.ap_ssid,
                    "attempts": s.attempts,
                    "boots": self.boots,
                }

            return dict(self._call(read) or {"state": "OFF"})

        def aps(args: dict[str, Any]) -> list[dict[str, Any]]:
            return [ap.to_json() for ap in self.radio.access_points()]

        def ap_set(args: dict[str, Any]) -> dict[str, Any]:
            try:
                ap = SimAccessPoint.from_json(args)
            except RadioConfigError as exc:
                raise BenchApiError(str(exc)) from None
            self.radio.add(ap)
            return ap.to_json()

        def ap_remove(args: dict[str, Any]) -> dict[str, Any]:
            ssid = args.get("ssid")
            if not isinstance(ssid, str):
                raise BenchApiError('wifi_ap_remove needs "ssid"')
            return {"ssid": ssid, "removed": self.radio.remove(ssid)}

        return {
            "wifi_status": status,
            "wifi_aps": aps,
            "wifi_ap_set": ap_set,
            "wifi_ap_remove": ap_remove,
        }
