"""The portal and DNS on real loopback sockets of an in-process emulator: the whole first-boot
flow, hostile and concurrent clients, and no password in any response or telemetry datagram."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import quote

import pytest

from firmware_ref.net import control_proto as cp
from firmware_ref.wifi.dns import build_query, parse_a_answer
from rig.emulator.bench_api import BenchClient
from rig.emulator.board import EmulatorOptions, PortPlan
from rig.emulator.process import InProcessEmulator
from rig.emulator.uros_service import default_services
from rig.emulator.wifi_service import WifiService
from rig.sim.radio import RadioTiming, SimAccessPoint, SimRadio

PASSWORD = "correct horse battery"
MAC = "7C:DF:A1:A2:B3:C4"


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[tuple[InProcessEmulator, WifiService, BenchClient]]:
    radio = SimRadio(
        [SimAccessPoint("HomeNet", PASSWORD, -48), SimAccessPoint("<b>Evil</b>", "x" * 8, -70)],
        RadioTiming(jitter_us=0),
    )
    wifi = WifiService(radio)
    opts = EmulatorOptions(state_dir=tmp_path, mac=MAC, ports=PortPlan.from_base(0), pace=False)
    with (
        InProcessEmulator(opts, services=[*default_services(), wifi]) as emu,
        BenchClient(emu.ready["control"]) as bench,
    ):
        yield emu, wifi, bench


def http(url_or_addr: str, raw: bytes, timeout_s: float = 5.0) -> bytes:
    hostport = url_or_addr.removeprefix("http://").rstrip("/")
    host, _, port = hostport.rpartition(":")
    with socket.create_connection((host, int(port)), timeout=timeout_s) as sock:
        sock.sendall(raw)
        chunks = []
        while data := sock.recv(65536):
            chunks.append(data)
    return b"".join(chunks)


def get(url: str, path: str = "/") -> bytes:
    return http(url, f"GET {path} HTTP/1.1\r\nHost: portal\r\n\r\n".encode())


def post_form(url: str, ssid: str, password: str) -> bytes:
    body = f"ssid={quote(ssid)}&password={quote(password)}".encode()
    head = (
        "POST /connect HTTP/1.1\r\nHost: portal\r\n"
        f"Origin: {url.rstrip('/')}\r\n"  # the form's own POST, as a browser sends it
        "Content-Type: application/x-www-form-urlencoded\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    )
    return http(url, head.encode() + body)


@pytest.mark.req("PROV-WIFI")
def test_first_boot_serves_the_portal_and_dns_and_restarts_into_station_mode(
    emulator: tuple[InProcessEmulator, WifiService, BenchClient],
) -> None:
    emu, _wifi, bench = emulator
    ready = emu.ready
    assert ready["ap_ssid"] == "RobotPlatform_B3C4"
    assert bench.call("wifi_status")["state"] == "AP_MODE"
    page = get(ready["portal"])
    assert page.startswith(b"HTTP/1.1 200 OK")
    assert b"HomeNet" in page and b"&lt;b&gt;Evil&lt;/b&gt;" in page and b"<b>Evil" not in page
    probe = get(ready["portal"], "/generate_204")
    assert probe.startswith(b"HTTP/1.1 302") and ready["portal"].encode() in probe

    host, _, port = ready["dns"].rpartition(":")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
        udp.settimeout(5)
        udp.sendto(build_query("connectivitycheck.gstatic.com"), (host, int(port)))
        assert parse_a_answer(udp.recv(512)) == (0, ["127.0.0.1"])

    answer = post_form(ready["portal"], "HomeNet", PASSWORD)
    assert answer.startswith(b"HTTP/1.1 200 OK") and b"restarting" in answer
    assert PASSWORD.encode() not in answer
    bench.call("advance", ms=1000)  # the restart delay
    status = bench.call("wifi_status")
    assert status["boots"] == 2 and status["state"] == "CONNECTING"
    assert status["source"] == "nvs"
    bench.call("advance", ms=1800)
    status = bench.call("wifi_status")
    assert (status["state"], status["ssid"], status["rssi_dbm"]) == ("CONNECTED", "HomeNet", -48)
    # station mode: the access point is gone, nothing answers on the portal or its DNS
    assert get(ready["portal"]) == b""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
        udp.settimeout(0.5)
        udp.sendto(build_query("example.org"), (host, int(port)))
        with pytest.raises(TimeoutError):
            udp.recv(512)


@pytest.mark.req("PROV-WIFI")
def test_wrong_credentials_after_the_restart_bring_the_portal_back(
    emulator: tuple[InProcessEmulator, WifiService, BenchClient],
) -> None:
    emu, _, bench = emulator
    assert post_form(emu.ready["portal"], "HomeNet", "not-the-passphrase").startswith(
        b"HTTP/1.1 200"
    )
    bench.call("advance", ms=1000)
    assert bench.call("wifi_status")["state"] == "CONNECTING"
    bench.call("advance", ms=7400)
    status = bench.call("wifi_status")
    assert (status["state"], status["failure"]) == ("AP_MODE", "wrong_passphrase")
    page = get(emu.ready["portal"])
    assert b"the passphrase was refused" in page and b"not-the-passphrase" not in page


def test_hostile_clients_get_errors_and_nothing_reaches_nvs(
    emulator: tuple[InProcessEmulator, WifiService, BenchClient],
) -> None:
    emu, _wifi, bench = emulator
    url = emu.ready["portal"]
    assert http(url, b"\x00\xff garbage\r\n\r\n").startswith(b"HTTP/1.1 400")
    assert http(url, b"GET / HTTP/1.1\r\nHost: x\r\nX: " + b"a" * 9000 + b"\r\n\r\n").startswith(
        b"HTTP/1.1 431"
    )
    big = b"POST /connect HTTP/1.1\r\nHost: x\r\nContent-Length: 5000\r\n\r\n" + b"a" * 5000
    assert http(url, big).startswith(b"HTTP/1.1 413")
    bad = post_form(url, "x" * 40, PASSWORD)
    assert bad.startswith(b"HTTP/1.1 400") and b"at most 32" in bad
    non_utf8 = (
        b"POST /connect HTTP/1.1\r\nHost: x\r\nContent-Type: application/x-www-form-urlencoded"
        b"\r\nOrigin: " + url.rstrip("/").encode() + b"\r\nContent-Length: 27\r\n\r\n"
        b"ssid=%ff%fe&password=123456"
    )
    assert http(url, non_utf8).startswith(b"HTTP/1.1 400")
    assert bench.call("wifi_status")["state"] == "AP_MODE"
    board = emu.board
    assert board.executor.call(lambda: board.store.load().wifi_ssid) is None


@pytest.mark.req("PROV-WIFI")
def test_many_concurrent_clients_are_all_answered(
    emulator: tuple[InProcessEmulator, WifiService, BenchClient],
) -> None:
    emu, wifi, bench = emulator
    url = emu.ready["portal"]
    results: list[bytes] = []
    lock = threading.Lock()

    def client(n: int) -> None:
        kind = n % 4
        if kind == 0:
            out = get(url)
        elif kind == 1:
            out = get(url, "/hotspot-detect.html")
        elif kind == 2:
            out = post_form(url, "é" * 20, PASSWORD)  # 40 bytes: refused
        else:
            out = http(url, b"GET / HTTP/1.1\r\n\r\n")  # no Host
        with lock:
            results.append(out)

    threads = [threading.Thread(target=client, args=(n,)) for n in range(48)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert len(results) == 48
    codes = sorted(r.split(b" ", 2)[1] for r in results)
    assert codes == sorted([b"200"] * 12 + [b"302"] * 12 + [b"400"] * 24)
    assert wifi.http_served == 36  # the 12 without Host are refused by the parser itself
    board = emu.board
    assert board.executor.call(lambda: board.store.load().wifi_ssid) is None
    assert bench.call("wifi_status")["state"] == "AP_MODE"


def test_a_slow_client_is_closed_with_408(
    emulator: tuple[InProcessEmulator, WifiService, BenchClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    import rig.emulator.wifi_service as service

    monkeypatch.setattr(service, "IDLE_TIMEOUT_S", 0.3)
    emu, _, _ = emulator
    assert http(emu.ready["portal"], b"GET / HTTP/1.1\r\nHo").startswith(b"HTTP/1.1 408")


@pytest.mark.req("PROV-WIFI")
def test_telemetry_datagrams_report_wifi_and_never_the_password(
    emulator: tuple[InProcessEmulator, WifiService, BenchClient],
) -> None:
    emu, _, bench = emulator
    ready = emu.ready
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as listener:
        listener.bind(("127.0.0.1", ready["telemetry_port"]))
        listener.settimeout(5)
        post_form(ready["portal"], "HomeNet", PASSWORD)
        bench.call("advance", ms=4000)
        listener.setblocking(False)  # a long advance lets telemetry out as it goes: skip it
        with contextlib.suppress(BlockingIOError):
            while listener.recv(2048):
                pass
        listener.settimeout(5)
        seen: list[bytes] = []
        for _ in range(20):
            bench.call("advance", ms=50)
            seen.append(listener.recv(2048))
    assert all(PASSWORD.encode() not in d for d in seen)
    last = cp.decode(seen[-1])
    assert isinstance(last, cp.Telemetry)
    assert (last.wifi_state, last.wifi_ssid, last.wifi_rssi_dbm) == (
        cp.WireWifiState.WIFI_CONNECTED,
        "HomeNet",
        -48,
    )


def test_a_board_side_failure_closes_one_connection_and_the_server_keeps_serving(
    emulator: tuple[InProcessEmulator, WifiService, BenchClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    emu, wifi, _ = emulator
    manager = wifi.manager
    assert manager is not None

    def broken(request: object) -> None:
        raise RuntimeError("injected portal failure")

    monkeypatch.setattr(manager, "http_request", broken)
    assert get(emu.ready["portal"]) == b""
    assert wifi.errors == 1 and isinstance(wifi.first_error, RuntimeError)
    monkeypatch.undo()
    assert get(emu.ready["portal"]).startswith(b"HTTP/1.1 200")


def test_connections_beyond_the_limit_are_closed_at_once(
    emulator: tuple[InProcessEmulator, WifiService, BenchClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    import rig.emulator.wifi_service as service

    monkeypatch.setattr(service, "MAX_CONNECTIONS", 8)
    emu, wifi, _ = emulator
    host, _, port = emu.ready["portal"].removeprefix("http://").rstrip("/").rpartition(":")
    idle = [socket.create_connection((host, int(port)), timeout=5) for _ in range(8)]
    try:
        extra = socket.create_connection((host, int(port)), timeout=5)  # accepted after them
        with contextlib.suppress(ConnectionResetError):  # or reset: either way, no answer
            assert extra.recv(10) == b""
        extra.close()
        assert wifi.http_refused == 1
    finally:
        for sock in idle:
            sock.close()
    deadline = time.monotonic() + 30  # the server notices the closed ones, and has slots again
    while time.monotonic() < deadline:
        try:
            if get(emu.ready["portal"]).startswith(b"HTTP/1.1 200"):
                break
        except ConnectionResetError:
            pass
        time.sleep(0.05)
    else:
        pytest.fail("the portal did not serve again after the idle connections closed")


def _post_raw(url: str, body: bytes, extra: str) -> bytes:
    head = (
        "POST /connect HTTP/1.1\r\nHost: portal\r\n"
        "Content-Type: application/x-www-form-urlencoded\r\n"
        f"{extra}Content-Length: {len(body)}\r\n\r\n"
    )
    return http(url, head.encode() + body)


@pytest.mark.req("PROV-WIFI")
def test_foreign_posts_and_posts_while_driving_or_under_authority_do_not_restart(
    emulator: tuple[InProcessEmulator, WifiService, BenchClient],
) -> None:
    """The campaign's portal flood: any client of the access point could post credentials
    (no Origin was needed) and the robot restarted a second later, dropping the operator;
    the failed join brought the portal back, so it repeated."""
    emu, _, bench = emulator
    url = emu.ready["portal"]
    board = emu.board
    body = f"ssid=HomeNet&password={quote(PASSWORD)}".encode()
    bench.call("advance", ms=250)  # past the relay self-test
    for extra in ["", "Origin: http://evil.example\r\n", "Origin: null\r\n",
                  "Referer: http://evil.example/\r\n"] * 5:  # fmt: skip
        assert _post_raw(url, body, extra).startswith(b"HTTP/1.1 403")
    fw = board.firmware
    assert fw is not None
    own = f"Origin: {url.rstrip('/')}\r\n"
    # driving: refused with the form and the reason, nothing saved
    board.executor.call(lambda: fw.cmd_vel_callback("uros", 0.3, 0.0, 0.0))
    bench.call("advance", ms=20)
    answer = _post_raw(url, body, own)
    assert answer.startswith(b"HTTP/1.1 409") and b"the motors are being driven" in answer
    assert PASSWORD.encode() not in answer
    bench.call("advance", ms=700)  # the cmd_vel timeout stops the motors
    # an operator holds authority (a DTLS session's claim): refused too
    stack = board.net.stack if board.net is not None else None
    assert stack is not None
    board.executor.call(lambda: stack.authority.request("dtls:op", "op-alice"))
    answer = _post_raw(url, body, own)
    assert answer.startswith(b"HTTP/1.1 409") and b"an operator holds control" in answer
    bench.call("advance", ms=1500)
    status = bench.call("wifi_status")
    assert (status["boots"], status["state"]) == (1, "AP_MODE")
    assert board.executor.call(lambda: board.store.load().wifi_ssid) is None
    # parked and released: the form's own submit is taken
    board.executor.call(lambda: stack.authority.release("dtls:op"))
    assert _post_raw(url, body, own).startswith(b"HTTP/1.1 200")
    bench.call("advance", ms=1000)
    assert bench.call("wifi_status")["boots"] == 2
