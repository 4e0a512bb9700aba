"""The network benchmark helpers against a loopback NetHost; prints the figures (-s)."""

from __future__ import annotations

import shutil
import sys
import threading
from pathlib import Path

import pytest
from net_fakes import OPERATOR_ID, ROBOT_ID, FakeTarget, make_store

from firmware_ref.net.dtls_server import DTLS_CIPHERS
from firmware_ref.net.stack import NetConfig, NetStack
from rig.emulator.clocks import MonotonicClock
from rig.emulator.net_host import NetHost
from rig.links.dtls_client import Credential, DtlsControlClient
from rig.net_bench import (
    Latency,
    NetBenchError,
    dtls_request_latency,
    openssl_handshake_s,
    openssl_session,
    plaintext_request_latency,
    rig_handshake_s,
    sessions_held,
)


def server_side_handshake_us(host: NetHost, address: tuple[str, int] | None) -> int:
    """The server's own handshake time of the newest session (or the one at ``address``)."""
    with host.locked() as stack:
        assert stack.dtls is not None
        infos = [i for i in stack.dtls.sessions() if i.established]
    if address is not None:
        infos = [i for i in infos if i.address == address]
    newest = max(infos, key=lambda i: i.started_us)
    assert newest.handshake_us is not None
    return newest.handshake_us


def test_latency_percentiles() -> None:
    lat = Latency.of([i / 1000 for i in range(1, 101)])
    assert lat.samples == 100
    assert lat.p50_ms == pytest.approx(50.5)
    assert lat.p99_ms == pytest.approx(99.0)
    assert lat.max_ms == pytest.approx(100.0)


@pytest.mark.slow
@pytest.mark.req("NET-DTLS")
def test_benchmark_figures_on_loopback(capsys: pytest.CaptureFixture[str]) -> None:
    store = make_store()
    stack = NetStack(MonotonicClock(), FakeTarget(), store, NetConfig(allow_plaintext_ctrl=True))
    robot = Credential(ROBOT_ID, store[ROBOT_ID])
    with NetHost(stack, lock=threading.RLock()) as host:
        lines = []
        for cipher in DTLS_CIPHERS:
            rig_s = rig_handshake_s("127.0.0.1", host.dtls_port, robot, cipher)
            assert 0 < rig_s < 0.5
            with DtlsControlClient("127.0.0.1", host.dtls_port, robot, ciphers=(cipher,)) as client:
                rig_server_us = server_side_handshake_us(host, client.local_address)
            line = f"{cipher}: rig client {rig_s * 1000:.2f} ms"
            if shutil.which("openssl"):
                ossl_s = openssl_handshake_s("127.0.0.1", host.dtls_port, robot, cipher)
                with openssl_session("127.0.0.1", host.dtls_port, robot, cipher):
                    ossl_server_us = server_side_handshake_us(host, None)
                line += (
                    f", openssl s_client {ossl_s * 1000:.2f} ms (client side, start-up "
                    f"removed); server-side rig {rig_server_us} us vs openssl "
                    f"{ossl_server_us} us (ratio {rig_server_us / max(ossl_server_us, 1):.2f})"
                )
            lines.append(line)
        with DtlsControlClient("127.0.0.1", host.dtls_port, robot, timeout_s=2.0) as client:
            dtls = dtls_request_latency(client, 100)
        plain = plaintext_request_latency("127.0.0.1", host.command_port, 100)
        operator = Credential(OPERATOR_ID, store[OPERATOR_ID])
        held = sessions_held("127.0.0.1", host.dtls_port, operator, attempts=6, timeout_s=0.5)
        assert host.error is None
    assert held == 4
    assert dtls.p50_ms < 50 and plain.p50_ms < 50
    lines += [
        f"request->reply over DTLS: {dtls.describe()}",
        f"request->reply over plaintext: {plain.describe()}",
        f"sessions held at once: {held}",
    ]
    with capsys.disabled():
        print("\n" + "\n".join(lines))


def _fake_openssl(tmp_path: Path, before: bytes, after: bytes) -> Path:
    """A stand-in for `openssl` that prints ``before``, the s_client success line, then
    ``after`` (what s_client echoes from the peer), and waits for stdin to close."""
    script = tmp_path / "openssl"
    script.write_text(
        f"#!{sys.executable}\n"
        "import sys\n"
        f"sys.stdout.buffer.write({before!r} + b'CONNECTION ESTABLISHED\\n' + {after!r})\n"
        "sys.stdout.flush()\n"
        "sys.stdin.read()\n"
    )
    script.chmod(0o700)
    return script


def test_openssl_session_survives_binary_output(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A binary datagram from the peer on s_client's stdout is not UTF-8 (it once raised
    # UnicodeDecodeError in text mode, under load in CI).
    junk = b"\xff\xfe\x80 binary \xc3\x28 record\n"
    fake = _fake_openssl(tmp_path, junk * 3, junk)
    monkeypatch.setattr("rig.net_bench.shutil.which", lambda name: str(fake))
    credential = Credential(ROBOT_ID, bytes(16))
    with openssl_session("127.0.0.1", 9, credential, DTLS_CIPHERS[0]) as elapsed:
        assert elapsed >= 0


def test_openssl_session_without_success_line_is_a_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    script = tmp_path / "openssl"
    script.write_text(f"#!{sys.executable}\nimport sys\nsys.stdout.buffer.write(b'\\xff x\\n')\n")
    script.chmod(0o700)
    monkeypatch.setattr("rig.net_bench.shutil.which", lambda name: str(script))
    session = openssl_session("127.0.0.1", 9, Credential(ROBOT_ID, bytes(16)), DTLS_CIPHERS[0])
    with pytest.raises(NetBenchError, match="could not handshake"), session:
        pass
