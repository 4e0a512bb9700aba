"""The network stack over real loopback sockets: rig DTLS client, openssl, plaintext, telemetry.

NetHost runs the firmware's NetStack in its thread; the rig's own link drivers (and openssl
s_client, a DTLS peer this project did not write) talk to it through the kernel's UDP stack.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
from net_fakes import OPERATOR_ID, OTHER_ID, ROBOT_ID, FakeTarget, make_store

from firmware_ref.hal import US_PER_S, Clock, SteppedClock
from firmware_ref.net.authority import AuthorityConfig
from firmware_ref.net.dtls_server import DTLS_CIPHERS
from firmware_ref.net.stack import NetConfig, NetStack
from rig.emulator.clocks import MonotonicClock
from rig.emulator.net_host import NetHost
from rig.links import control_codec as cp
from rig.links.dtls_client import Credential, DtlsControlClient, DtlsLinkError
from rig.links.telemetry import TelemetryListener

OPENSSL = shutil.which("openssl")
# Real-clock deadlines for conditions: generous, so a loaded CI runner still passes; a healthy
# run meets each in milliseconds. Timing itself is asserted on stepped clocks elsewhere.
LONG_S = 10.0


def eventually(condition: Callable[[], bool], timeout_s: float = 3 * LONG_S) -> bool:
    """Poll ``condition`` until it holds or ``timeout_s`` of wall time has passed."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


@dataclass
class Bench:
    clock: Clock
    store: dict[str, bytes]
    target: FakeTarget
    stack: NetStack
    host: NetHost
    lock: threading.RLock

    def client(
        self, identity: str = ROBOT_ID, key: bytes | None = None, **kw: object
    ) -> DtlsControlClient:
        cred = Credential(identity, self.store[identity] if key is None else key)
        c = DtlsControlClient("127.0.0.1", self.host.dtls_port, cred, timeout_s=LONG_S, **kw)  # type: ignore[arg-type]
        self._clients.append(c)
        return c

    def advance(self, us: int) -> None:
        assert isinstance(self.clock, SteppedClock)
        with self.lock:
            self.clock.advance_us(us)

    def counters(self) -> dict[str, int]:
        with self.lock:
            return self.stack.counters()

    def __post_init__(self) -> None:
        self._clients: list[DtlsControlClient] = []

    def close(self) -> None:
        for c in self._clients:
            c.close()
        self.host.stop()
        assert self.host.error is None, self.host.error


def make_bench(
    clock: Clock | None = None, telemetry_port: int | None = None, **config: object
) -> Bench:
    clock = clock or MonotonicClock()
    store = make_store()
    target = FakeTarget()
    stack = NetStack(clock, target, store, NetConfig(**config))  # type: ignore[arg-type]
    lock = threading.RLock()
    dest = None if telemetry_port is None else ("127.0.0.1", telemetry_port)
    host = NetHost(stack, telemetry_dest=dest, lock=lock).start()
    return Bench(clock, store, target, stack, host, lock)


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = make_bench()
    yield b
    b.close()


@pytest.fixture
def stepped() -> Iterator[Bench]:
    b = make_bench(SteppedClock())
    yield b
    b.close()


@pytest.mark.req("NET-DTLS")
@pytest.mark.parametrize("cipher", DTLS_CIPHERS)
def test_rig_client_handshakes_with_each_allowed_cipher(bench: Bench, cipher: str) -> None:
    c = bench.client(ciphers=(cipher,))
    elapsed = c.connect()
    assert c.cipher == cipher
    assert 0 < elapsed < LONG_S
    reply = c.velocity(0.3)
    assert reply.result is cp.ResultCode.ACCEPTED
    assert reply.flags & cp.ReplyFlag.HOLDS_AUTHORITY
    tele = c.receive_telemetry(timeout_s=LONG_S)  # every session gets telemetry
    assert tele.authority_holder == ROBOT_ID
    assert tele.sessions == 1


@pytest.mark.req("NET-DTLS")
@pytest.mark.parametrize(
    ("identity", "key", "ciphers"),
    [
        (ROBOT_ID, None, ("TLS-PSK-WITH-AES-128-CBC-SHA256",)),
        (OPERATOR_ID, os.urandom(32), DTLS_CIPHERS),
        ("robot-000000000000", os.urandom(16), DTLS_CIPHERS),
    ],
    ids=["cbc-suite", "wrong-key", "unknown-identity"],
)
def test_rig_client_refused(
    bench: Bench, identity: str, key: bytes | None, ciphers: tuple[str, ...]
) -> None:
    c = bench.client(identity, key, ciphers=ciphers)
    with pytest.raises(DtlsLinkError) as info:
        c.connect()
    assert "handshake" in str(info.value)
    for k in bench.store.values():
        assert k.hex() not in str(info.value)
    assert bench.stack.dtls is not None
    dtls = bench.stack.dtls

    def failed_and_forgotten() -> bool:
        with bench.lock:
            return dtls.counters.handshakes_failed >= 1 and dtls.per_client_state_count == 0

    assert eventually(failed_and_forgotten)
    with bench.lock:
        assert dtls.per_client_state_count == 0
        assert dtls.counters.handshakes_failed == 1


@pytest.mark.req("NET-DTLS")
def test_spoofed_client_hello_flood_leaves_no_state(bench: Bench) -> None:
    from test_dtls_server import client_hello

    hello = client_hello()
    flooders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(300)]
    try:
        for s in flooders:
            s.sendto(hello, ("127.0.0.1", bench.host.dtls_port))
        # the kernel may drop part of a burst: wait until what arrived is all answered
        deadline = time.monotonic() + 3 * LONG_S
        seen = -1
        while time.monotonic() < deadline:
            time.sleep(0.1)
            now = bench.counters()
            if now["dtls.datagrams_in"] == now["dtls.hello_verify_sent"] == seen:
                break
            seen = now["dtls.hello_verify_sent"]
        counters = bench.counters()
        # every hello that reached the server was answered statelessly
        assert counters["dtls.hello_verify_sent"] == counters["dtls.datagrams_in"] >= 200
        assert counters["dtls.handshakes_started"] == 0
        with bench.lock:
            assert bench.stack.dtls is not None
            assert bench.stack.dtls.per_client_state_count == 0
    finally:
        for s in flooders:
            s.close()
    c = bench.client()
    c.connect()
    assert c.ping(42).token == 42


@pytest.mark.req("NET-AUTH")
def test_authority_over_sockets_claim_refuse_idle_release(stepped: Bench) -> None:
    a, b = stepped.client(), stepped.client(OPERATOR_ID)
    a.connect()
    b.connect()
    assert a.velocity(0.2).flags & cp.ReplyFlag.HOLDS_AUTHORITY
    assert b.velocity(0.2).result is cp.ResultCode.NOT_AUTHORITY
    stepped.advance(30 * US_PER_S - 1)
    assert b.velocity(0.2).result is cp.ResultCode.NOT_AUTHORITY
    stepped.advance(1)
    reply = b.velocity(0.2)
    assert reply.result is cp.ResultCode.ACCEPTED and reply.flags & cp.ReplyFlag.HOLDS_AUTHORITY
    assert a.velocity(0.2).result is cp.ResultCode.NOT_AUTHORITY
    assert b.release().result is cp.ResultCode.ACCEPTED
    assert a.velocity(0.2).flags & cp.ReplyFlag.HOLDS_AUTHORITY  # transfer: next sender claims
    calls = [c for c in stepped.target.calls if c[0] == "cmd_vel"]
    assert [c[1] for c in calls] == [f"dtls:{ROBOT_ID}", f"dtls:{OPERATOR_ID}", f"dtls:{ROBOT_ID}"]


@pytest.mark.req("NET-ALLOWLIST")
def test_allowlist_over_sockets() -> None:
    b = make_bench(authority=AuthorityConfig(allowlist=frozenset({OTHER_ID})))
    try:
        robot, other = b.client(), b.client(OTHER_ID)
        robot.connect()
        other.connect()
        assert robot.velocity(0.1).result is cp.ResultCode.NOT_OPERATOR
        assert robot.set_speed_limit(0.4).result is cp.ResultCode.NOT_OPERATOR
        assert other.velocity(0.1).result is cp.ResultCode.ACCEPTED
        assert [c[1] for c in b.target.calls] == [f"dtls:{OTHER_ID}"]
    finally:
        b.close()


def _udp_exchange(port: int, payload: bytes, timeout_s: float = LONG_S) -> bytes | None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout_s)
        s.sendto(payload, ("127.0.0.1", port))
        try:
            return s.recv(65536)
        except TimeoutError:
            return None


@pytest.mark.req("NET-UDP")
def test_plaintext_port_drops_by_default(bench: Bench) -> None:
    for msg in (cp.Velocity(1, 0.5, 0, 0), cp.SoftStop(2), cp.RecoveryConfirm(3)):
        assert _udp_exchange(bench.host.command_port, cp.encode(msg), 0.1) is None
    assert bench.target.calls == []
    assert bench.counters()["plaintext.dropped_disabled"] == 3


@pytest.mark.req("NET-UDP")
@pytest.mark.req("SAFE-CLAMP")
def test_plaintext_port_with_the_option_is_still_clamped() -> None:
    b = make_bench(allow_plaintext_ctrl=True)
    try:
        raw = _udp_exchange(b.host.command_port, cp.encode(cp.Velocity(1, 2.5, 0.0, 0.0)))
        assert raw is not None
        reply = cp.decode(raw)
        assert isinstance(reply, cp.Reply)
        assert reply.result is cp.ResultCode.CLAMPED
        assert b.target.calls[0][0] == "cmd_vel" and b.target.calls[0][2] == 2.5
    finally:
        b.close()


@pytest.mark.req("NET-UDP")
def test_bad_datagrams_on_every_port_crash_nothing_and_move_nothing(bench: Bench) -> None:
    c = bench.client()
    c.connect()
    c.ping()
    # capture a real encrypted request to replay it later
    c.send_raw(cp.encode(cp.Ping(c.next_seq(), 5)))
    c.pump(0.05)
    dtls_in = bench.counters()["dtls.datagrams_in"]
    bad = [
        b"",
        b"\x00",
        os.urandom(64),
        os.urandom(1400),
        bytes(4000),  # oversized
        cp.encode(cp.Velocity(99, 0.5, 0, 0)),  # plaintext request sent to the DTLS port
        cp.encode(cp.Velocity(99, 0.5, 0, 0))[:-3],  # truncated
        b"\x16\xfe\xfd\x00\x00\x00\x00\x00\x00\x00\x00\x00\x10\x01",  # truncated ClientHello
    ]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for port in (bench.host.dtls_port, bench.host.command_port):
            for d in bad:
                s.sendto(d, ("127.0.0.1", port))
    # the client's own socket: garbage from the session's address
    c._sock.send(os.urandom(80))
    # every datagram sent above has been read and judged (loopback drops none of 17)
    assert eventually(lambda: bench.counters()["plaintext.received"] == len(bad)
                      and bench.counters()["dtls.datagrams_in"] >= dtls_in + len(bad) + 1)
    counters = bench.counters()
    assert bench.host.error is None
    assert bench.target.calls == []
    assert counters["plaintext.dropped_disabled"] == len(bad)
    assert counters["dtls.oversized"] == 1
    assert counters["dtls.not_client_hello"] >= 5
    assert counters["dtls.records_rejected"] >= 1
    assert counters["dropped_total"] >= 2 * len(bad) - 2
    assert c.ping(7).token == 7  # the session survived it all


@pytest.mark.req("NET-UDP")
def test_replayed_dtls_datagram_is_dropped(bench: Bench) -> None:
    class Recorder(DtlsControlClient):
        last: bytes = b""

        def _flush(self) -> None:
            pending = self._buffer.peek_outgoing(65536)
            if pending:
                self.last = bytes(pending)
            super()._flush()

    cred = Credential(ROBOT_ID, bench.store[ROBOT_ID])
    c = Recorder("127.0.0.1", bench.host.dtls_port, cred, timeout_s=LONG_S)
    try:
        c.connect()
        assert c.velocity(0.1).result is cp.ResultCode.ACCEPTED
        record = c.last
        before = bench.counters()["dtls.records_rejected"]
        for _ in range(3):
            c._sock.send(record)
        assert eventually(lambda: bench.counters()["dtls.records_rejected"] >= before + 3)
        assert bench.counters()["dtls.records_rejected"] == before + 3
        assert len(bench.target.calls) == 1
    finally:
        c.close()


@pytest.mark.req("NET-UDP")
def test_udp_telemetry_reaches_the_listener_decodable_and_in_sequence() -> None:
    # The 20 Hz period itself is asserted exactly on a stepped clock
    # (test_net_udp_plain.py); over real sockets on a loaded 2-core CI machine only the flow,
    # the numbering and the decoding are checked, so this test cannot flake on timing.
    with TelemetryListener("127.0.0.1", 0) as listener:
        b = make_bench(telemetry_port=listener.port)
        try:
            first = listener.receive(LONG_S)
            assert first is not None
            assert first.state is cp.WireSafetyState.SAFETY_NORMAL
            rate = listener.measure_rate(1.0)
        finally:
            b.close()
    assert rate.count >= 5, rate.describe()
    assert rate.seq_gaps == 0
    assert rate.undecodable == 0


def test_listener_counts_undecodable_datagrams() -> None:
    with (
        TelemetryListener("127.0.0.1", 0) as listener,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s,
    ):
        s.sendto(b"not telemetry", listener.address)
        s.sendto(cp.encode(cp.Ping(1)), listener.address)
        assert listener.receive(0.2) is None
        assert listener.undecodable == 2


def _s_client(
    port: int, identity: str, key: bytes, cipher: str
) -> subprocess.CompletedProcess[str]:
    assert OPENSSL is not None
    return subprocess.run(
        [
            OPENSSL, "s_client", "-dtls1_2", "-brief",
            "-connect", f"127.0.0.1:{port}",
            "-psk", key.hex(), "-psk_identity", identity,
            "-cipher", cipher,
        ],
        stdin=subprocess.DEVNULL,
        capture_output=True,
        # s_client prints what the board sends: telemetry datagrams once the session is up,
        # binary, so undecodable bytes are replaced instead of failing the decode
        encoding="utf-8", errors="replace",
        timeout=20,
        check=False,
    )  # fmt: skip


@pytest.mark.req("NET-DTLS")
@pytest.mark.skipif(OPENSSL is None, reason="openssl is not installed")
@pytest.mark.parametrize(
    ("cipher", "suite"),
    [
        ("PSK-AES128-GCM-SHA256", "TLS-PSK-WITH-AES-128-GCM-SHA256"),
        ("PSK-AES256-GCM-SHA384", "TLS-PSK-WITH-AES-256-GCM-SHA384"),
    ],
)
def test_openssl_s_client_completes_a_handshake(bench: Bench, cipher: str, suite: str) -> None:
    result = _s_client(bench.host.dtls_port, OPERATOR_ID, bench.store[OPERATOR_ID], cipher)
    output = result.stdout + result.stderr
    assert "CONNECTION ESTABLISHED" in output, output
    assert cipher in output
    counters = bench.counters()
    assert counters["dtls.handshakes_completed"] == 1
    assert counters["dtls.hello_verify_sent"] == 1
    # openssl sent close_notify on EOF: its session is gone
    with bench.lock:
        assert bench.stack.dtls is not None
        infos = bench.stack.dtls.sessions()
    assert all(i.cipher == suite for i in infos)


@pytest.mark.req("NET-DTLS")
@pytest.mark.skipif(OPENSSL is None, reason="openssl is not installed")
@pytest.mark.parametrize("cipher", ["PSK-AES128-CBC-SHA256", "PSK-AES256-CBC-SHA384"])
def test_openssl_s_client_cbc_suite_is_refused(bench: Bench, cipher: str) -> None:
    result = _s_client(bench.host.dtls_port, OPERATOR_ID, bench.store[OPERATOR_ID], cipher)
    output = result.stdout + result.stderr
    assert result.returncode != 0
    assert "CONNECTION ESTABLISHED" not in output
    assert "handshake failure" in output
    counters = bench.counters()
    assert counters["dtls.handshakes_completed"] == 0
    assert counters["dtls.handshakes_failed"] == 1


@pytest.mark.req("NET-DTLS")
@pytest.mark.skipif(OPENSSL is None, reason="openssl is not installed")
def test_openssl_s_client_wrong_key_is_refused(bench: Bench) -> None:
    result = _s_client(bench.host.dtls_port, OPERATOR_ID, os.urandom(32), "PSK-AES128-GCM-SHA256")
    assert "CONNECTION ESTABLISHED" not in result.stdout + result.stderr
    assert bench.counters()["dtls.handshakes_completed"] == 0


def test_a_failing_target_does_not_take_the_host_down() -> None:
    class Exploding(FakeTarget):
        def cmd_vel(
            self, source: str, vx_mps: float, vy_mps: float, wz_radps: float
        ) -> cp.ResultCode:
            if vx_mps == 9.0:
                raise RuntimeError("firmware bug")
            return super().cmd_vel(source, vx_mps, vy_mps, wz_radps)

    store = make_store()
    stack = NetStack(MonotonicClock(), Exploding(), store)
    host = NetHost(stack, lock=threading.RLock()).start()
    client = DtlsControlClient(
        "127.0.0.1", host.dtls_port, Credential(ROBOT_ID, store[ROBOT_ID]), timeout_s=3.0
    )
    try:
        client.connect()
        with pytest.raises(DtlsLinkError):
            client.velocity(9.0)
        assert client.velocity(0.1).result is cp.ResultCode.ACCEPTED
        assert host.internal_errors == 1
        assert isinstance(host.error, RuntimeError)
    finally:
        client.close()
        host.stop()
