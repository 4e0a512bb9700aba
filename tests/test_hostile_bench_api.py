"""Hostile and careless clients on the bench API: lines that used to kill its thread, the tail
of an over-long line, a connection flood, a client that never reads, and operations that wait
(``wait_state`` on real time, a long stepped ``advance``) while other clients carry on."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from rig.emulator.bench_api import (
    MAX_CLIENTS,
    MAX_LINE_BYTES,
    MAX_OUTPUT_BYTES,
    BenchApiError,
    BenchApiServer,
    BenchClient,
    Dispatcher,
    parse_request,
)
from rig.emulator.board import EmulatorOptions, PortPlan
from rig.emulator.process import InProcessEmulator

# A loopback reply takes milliseconds; a client held up behind another waits seconds (the old
# server blocked 5 s per send, or for a whole wait/advance). Generous against a busy machine,
# far below what a stall costs.
QUICK_S = 4.0


def _until(cond: Any, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.02)


def _connect(address: str) -> socket.socket:
    host, _, port = address.rpartition(":")
    return socket.create_connection((host, int(port)), timeout=30)


def _replies(sock: socket.socket, count: int) -> list[dict[str, Any]]:
    data = b""
    while data.count(b"\n") < count:
        chunk = sock.recv(65536)
        assert chunk, f"connection closed after {data!r}"
        data += chunk
    return [json.loads(line) for line in data.splitlines()[:count]]


class Recorder:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def handlers(self) -> dict[str, Any]:
        def press(args: dict[str, Any]) -> str:
            self.calls.append("press")
            return "pressed"

        return {
            "press": press,
            "ping": lambda args: "pong",
            "big": lambda args: "x" * (256 * 1024),
        }


@pytest.fixture
def served() -> Iterator[tuple[BenchApiServer, Recorder]]:
    rec = Recorder()
    server = BenchApiServer(Dispatcher(rec.handlers()))
    server.start()
    yield server, rec
    server.stop()


# -- lines that used to kill the thread -----------------------------------------------------

@pytest.mark.parametrize(
    ("line", "message"),
    [
        (b"[" * 50_000, "nested too deeply"),
        (b'{"id": ' + b"7" * 5000 + b', "op": "ping"}', "not JSON"),
        (b'{"op": "ping", "args": ' + b'{"a": ' * 30_000 + b"1" + b"}" * 30_001, "nested"),
        (b'{"op": "ping", "id": true}', '"id"'),
    ],
    ids=["50000-brackets", "5000-digit-id", "deep-args", "bool-id"],
)
def test_parse_request_turns_any_malformed_line_into_an_error(line: bytes, message: str) -> None:
    with pytest.raises(BenchApiError, match=message):
        parse_request(line)


def test_the_lines_that_killed_the_thread_get_error_replies_and_it_serves_on(
    served: tuple[BenchApiServer, Recorder],
) -> None:
    server, _ = served
    with _connect(server.address) as sock:
        sock.sendall(b"[" * 50_000 + b"\n")
        sock.sendall(b'{"id": ' + b"9" * 5000 + b', "op": "ping"}\n')
        sock.sendall(b'{"id": 3, "op": "ping"}\n')
        deep, digits, ok = _replies(sock, 3)
    assert not deep["ok"] and "nested too deeply" in deep["error"]
    assert not digits["ok"] and "not JSON" in digits["error"]
    assert ok == {"id": 3, "ok": True, "result": "pong"}
    with BenchClient(server.address, timeout_s=QUICK_S) as client:
        assert client.call("ping") == "pong"
    assert server.internal_errors == 0


# -- over-long lines ----------------------------------------------------------------------------

def test_the_tail_of_an_over_long_line_is_never_executed(
    served: tuple[BenchApiServer, Recorder],
) -> None:
    server, rec = served
    with _connect(server.address) as sock:
        # 200 KB of spaces, then a request on the same line: all of it is discarded
        sock.sendall(b" " * 200_000 + b'{"id": 1, "op": "press"}\n')
        sock.sendall(b'{"id": 2, "op": "ping"}\n')
        refused, ok = _replies(sock, 2)
    assert not refused["ok"] and "longer than" in refused["error"]
    assert ok["id"] == 2 and ok["result"] == "pong"
    assert rec.calls == []


def test_an_over_long_line_sent_in_one_piece_with_its_newline_is_discarded_too(
    served: tuple[BenchApiServer, Recorder],
) -> None:
    server, rec = served
    with _connect(server.address) as sock:
        line = b'{"id": 1, "op": "press", "pad": "' + b"p" * MAX_LINE_BYTES + b'"}\n'
        sock.sendall(line + b'{"id": 2, "op": "ping"}\n')
        refused, ok = _replies(sock, 2)
    assert not refused["ok"] and ok["result"] == "pong" and rec.calls == []


# -- connection flood ---------------------------------------------------------------------------

def test_connections_over_the_cap_get_a_refusal_line_then_close(
    served: tuple[BenchApiServer, Recorder],
) -> None:
    server, _ = served
    held = [_connect(server.address) for _ in range(MAX_CLIENTS)]
    try:
        _until(lambda: server.client_count == MAX_CLIENTS)
        with _connect(server.address) as extra:
            data = b""
            while chunk := extra.recv(4096):
                data += chunk
        reply = json.loads(data)
        assert reply["ok"] is False and f"at most {MAX_CLIENTS}" in reply["error"]
        assert server.refused == 1
        with pytest.raises(BenchApiError, match="too many bench API connections"):
            BenchClient(server.address, timeout_s=QUICK_S).call("ping")
        held.pop().close()
        _until(lambda: server.client_count < MAX_CLIENTS)
        with BenchClient(server.address, timeout_s=QUICK_S) as client:
            assert client.call("ping") == "pong"
    finally:
        for sock in held:
            sock.close()


# -- a client that never reads ----------------------------------------------------------------

def test_a_client_that_never_reads_stalls_nobody_and_is_dropped(
    served: tuple[BenchApiServer, Recorder],
) -> None:
    server, _ = served
    with _connect(server.address) as lazy:
        lazy.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        burst = b"".join(b'{"id": %d, "op": "big"}\n' % i for i in range(60))
        lazy.sendall(burst)  # 60 x 256 KiB of replies it will never read
        with BenchClient(server.address, timeout_s=QUICK_S) as busy:
            for _ in range(30):
                assert busy.call("ping") == "pong"
        _until(lambda: server.dropped_slow == 1)
        with BenchClient(server.address, timeout_s=QUICK_S) as busy:
            assert busy.call("ping") == "pong"
    assert MAX_OUTPUT_BYTES < 60 * 256 * 1024


# -- operations that wait ---------------------------------------------------------------------

def _emulator(tmp_path: Path, clock: str) -> InProcessEmulator:
    return InProcessEmulator(EmulatorOptions(
        state_dir=tmp_path / "state", mac="7C:DF:A1:00:00:43",
        clock="real" if clock == "real" else "stepped", ports=PortPlan.from_base(0), pace=False,
    ))


def test_wait_state_on_real_time_blocks_only_its_own_client(tmp_path: Path) -> None:
    with _emulator(tmp_path, "real") as emu:
        address = emu.ready["control"]
        result: dict[str, Any] = {}

        def waiter() -> None:
            with BenchClient(address, timeout_s=60) as c:
                result.update(c.call("wait_state", state="SAFETY_ESTOPPED", timeout_ms=30_000))

        thread = threading.Thread(target=waiter)
        started = time.monotonic()
        thread.start()
        with BenchClient(address, timeout_s=QUICK_S) as other:
            _until(lambda: emu.board.api is not None and emu.board.api.client_count == 2)
            for _ in range(10):
                assert other.call("hello")["clock"] == "real"
                other.call("status")
            # the wait ends at the transition, not at its timeout
            other.call("estop", action="press")
            thread.join(30)
        assert result["reached"] is True and result["state"] == "SAFETY_ESTOPPED"
        assert time.monotonic() - started < 25


def test_a_long_stepped_advance_lets_other_clients_interleave(tmp_path: Path) -> None:
    with _emulator(tmp_path, "stepped") as emu:
        address = emu.ready["control"]
        errors: list[BaseException] = []

        def advancer() -> None:
            try:
                with BenchClient(address, timeout_s=600) as c:
                    c.call("advance", ms=600_000)
            except BaseException as exc:  # the emulator stops under it at the end
                errors.append(exc)

        thread = threading.Thread(target=advancer, daemon=True)
        with BenchClient(address, timeout_s=QUICK_S) as other:
            start = other.call("status")["now_us"]
            thread.start()
            _until(lambda: other.call("status")["now_us"] > start + 1_000_000)
            # our operations until board time has moved between two of them (a starved host
            # can serve ten of them inside one of the advance's chunks: a fixed count of five
            # once saw one time only, at load 6 on 2 cores)
            seen = [other.call("status")["now_us"]]
            deadline = time.monotonic() + 60.0
            while seen[-1] == seen[0]:
                assert time.monotonic() < deadline, f"board time stood at {seen[0]} us"
                assert other.call("hello")["protocol"] == 1
                seen.append(other.call("status")["now_us"])
            # time moved between our operations: they ran between the advance's chunks
            assert seen == sorted(seen) and seen[-1] > seen[0]
            assert seen[-1] < start + 600_000_000  # and the advance was still going
