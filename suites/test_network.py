"""NET-UROS, NET-DTLS, NET-AUTH, NET-ALLOWLIST, NET-UDP: what each channel offers and what it
refuses, black box over the UART, DTLS and UDP."""

from __future__ import annotations

import socket
import time
from typing import Any

import pytest

from firmware_ref.net.control_proto import ReplyFlag, ResultCode
from rig.links.dtls_client import Credential, DtlsControlClient, DtlsLinkError
from suites.conftest import (
    CONTROL_PERIOD_MS,
    board_time_when,
    drive,
    now_us,
    state,
    uros_cmd_vel,
)

AUTHORITY_IDLE_MS = 30_000.0


# -- NET-UROS --------------------------------------------------------------------------------

@pytest.mark.req("NET-UROS")
def test_uros_graph_has_sensor_topics_cmd_vel_and_safety_services(uros: Any) -> None:
    topics = {t.name: t for t in uros.agent.topics()}
    for name in ("/ultrasonic/front", "/imu/data", "/odom", "/emergency_stop_state",
                 "/safety_state"):
        assert name in topics and topics[name].publishers >= 1, name
    assert topics["/cmd_vel"].subscribers >= 1
    services = {s.name for s in uros.agent.services()}
    assert {"/safety/confirm_reset", "/safety/reset", "/safety/set_speed_limit",
            "/safety/get_speed_limit"} <= services


@pytest.mark.req("NET-UROS")
def test_uros_sensor_samples_decode_and_state_reports_normal(uros: Any) -> None:
    imu = uros.next_sample("/imu/data")
    assert "linear_acceleration" in imu
    rng = uros.next_sample("/ultrasonic/front")
    assert "range" in rng
    states = [uros.next_sample("/safety_state")["data"] for _ in range(2)]
    assert "SAFETY_NORMAL" in states[-1]


@pytest.mark.req("NET-UROS")
def test_uros_cmd_vel_drives_and_a_non_finite_one_stops(target: Any, uros: Any) -> None:
    uros_cmd_vel(target, uros, 0.3)
    target.wait(20)
    assert drive(target) > 0
    uros_cmd_vel(target, uros, float("nan"))
    target.wait(20)
    assert drive(target) == 0


@pytest.mark.req("NET-UROS")
@pytest.mark.emulator_only("corrupts the UART through the bench API")
def test_uros_link_survives_bit_errors(target: Any, uros: Any, faults: Any) -> None:
    faults.uart(bit_error_rate=1e-3)
    try:
        for _ in range(3):
            uros.next_sample("/imu/data")
    finally:
        faults.clear("uart")
    assert uros.call("/safety/get_speed_limit")["limit_mps"] == pytest.approx(1.0)


# -- NET-DTLS --------------------------------------------------------------------------------

@pytest.mark.req("NET-DTLS")
def test_dtls_handshake_uses_aes_gcm_and_carries_requests(operator: Any, measure: Any) -> None:
    assert "GCM" in operator.cipher.upper()
    assert operator.ping(7).token == 7
    if operator.handshake_s is not None:
        measure("DTLS handshake (wall)", operator.handshake_s * 1000, None, "ms")


@pytest.mark.req("NET-DTLS")
@pytest.mark.parametrize("cipher", ["TLS-PSK-WITH-AES-128-CBC-SHA256",
                                    "TLS-PSK-WITH-CHACHA20-POLY1305-SHA256"])
def test_dtls_non_gcm_cipher_suites_are_refused(target: Any, credentials: Any,
                                                cipher: str) -> None:
    cred = credentials.choose("op-alice")
    client = DtlsControlClient(target.info.host, target.info.dtls_port, cred,
                               ciphers=(cipher,), timeout_s=1.5)
    try:
        with pytest.raises(DtlsLinkError):
            client.connect()
    finally:
        client.close()


@pytest.mark.req("NET-DTLS")
@pytest.mark.parametrize("who", ["unknown identity", "wrong key"])
def test_dtls_unknown_identity_or_wrong_key_gets_no_session(target: Any, credentials: Any,
                                                            who: str) -> None:
    good = credentials.choose("op-alice")
    cred = (Credential("op-mallory", b"m" * 32, "operator") if who == "unknown identity"
            else Credential(good.identity, bytes(32), "operator"))
    client = DtlsControlClient(target.info.host, target.info.dtls_port, cred, timeout_s=1.5)
    try:
        with pytest.raises(DtlsLinkError):
            client.connect()
    finally:
        client.close()
    target.wait(20)
    assert drive(target) == 0


@pytest.mark.req("NET-DTLS")
def test_dtls_client_hello_without_cookie_gets_hello_verify_and_no_state(target: Any) -> None:
    before = target.actions.counters()["net"]
    # a minimal DTLS 1.2 ClientHello record (no cookie): the server must answer with a
    # HelloVerifyRequest and keep nothing for this peer
    body = (b"\xfe\xfd" + bytes(32) + b"\x00" + b"\x00" + b"\x00\x02\x00\xa8" + b"\x01\x00")
    hs = b"\x01" + len(body).to_bytes(3, "big") + b"\x00\x00" + b"\x00\x00\x00" + \
        len(body).to_bytes(3, "big") + body
    record = b"\x16\xfe\xff" + bytes(8) + len(hs).to_bytes(2, "big") + hs
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(2.0)
        sock.sendto(record, (target.info.host, target.info.dtls_port))
        answer = sock.recv(2048)
    assert answer[0] == 0x16 and answer[13] == 3  # handshake record, HelloVerifyRequest
    after = target.actions.counters()["net"]
    assert after["dtls.hello_verify_sent"] == before["dtls.hello_verify_sent"] + 1
    assert after["dtls.sessions"] == before["dtls.sessions"]
    assert after["dtls.handshakes_in_progress"] == before["dtls.handshakes_in_progress"]


@pytest.mark.req("NET-DTLS")
@pytest.mark.req("NET-AUTH")
def test_dtls_reconnect_within_60_s_resumes_and_keeps_authority(target: Any, dtls: Any,
                                                               operator2: Any) -> None:
    first = dtls(identity="op-alice")
    assert first.velocity(0.2).flags & ReplyFlag.HOLDS_AUTHORITY
    first.close()
    target.wait(5000)
    again = dtls(identity="op-alice")
    reply = again.velocity(0.2)
    assert reply.result == ResultCode.ACCEPTED
    assert reply.flags & ReplyFlag.RESUMED and reply.flags & ReplyFlag.HOLDS_AUTHORITY
    assert operator2.velocity(0.2).result == ResultCode.NOT_AUTHORITY


# -- NET-AUTH / NET-ALLOWLIST ----------------------------------------------------------------

@pytest.mark.req("NET-AUTH")
def test_first_sender_claims_others_get_not_authority_and_telemetry_only(
    target: Any, operator: Any, operator2: Any
) -> None:
    reply = operator.velocity(0.3)
    assert reply.result == ResultCode.ACCEPTED and reply.flags & ReplyFlag.HOLDS_AUTHORITY
    target.wait(20)
    held = drive(target)
    other = operator2.velocity(1.0)
    assert other.result == ResultCode.NOT_AUTHORITY
    assert not other.flags & ReplyFlag.HOLDS_AUTHORITY
    target.wait(20)
    assert drive(target) == pytest.approx(held)
    seen = operator2.counters.telemetry
    # telemetry goes out at 20 Hz of board time; the plugin's wait drains the clients
    deadline = time.monotonic() + 30.0
    while operator2.counters.telemetry <= seen and time.monotonic() < deadline:
        target.wait(50)
    assert operator2.counters.telemetry > seen, "the non-holder got no telemetry"


@pytest.mark.req("NET-AUTH")
def test_explicit_release_lets_the_next_sender_claim(operator: Any, operator2: Any) -> None:
    operator.velocity(0.2)
    assert operator2.release().result == ResultCode.NOT_AUTHORITY  # only the holder releases
    assert operator.release().result == ResultCode.ACCEPTED
    reply = operator2.velocity(0.2)
    assert reply.result == ResultCode.ACCEPTED and reply.flags & ReplyFlag.HOLDS_AUTHORITY
    assert operator.velocity(0.2).result == ResultCode.NOT_AUTHORITY


@pytest.mark.req("NET-AUTH")
def test_authority_is_released_after_30_s_idle(target: Any, operator: Any, operator2: Any,
                                               measure: Any) -> None:
    assert operator.velocity(0.2).flags & ReplyFlag.HOLDS_AUTHORITY
    t_cmd = now_us(target)  # board time stands still between the reply and this read

    # the holder's pings do not count as commands, and each reply says whether it still
    # holds authority: probe with them every 1 s, then every 1 ms around the spec
    def released() -> bool:
        return not operator.ping(1).flags & ReplyFlag.HOLDS_AUTHORITY

    early = AUTHORITY_IDLE_MS - CONTROL_PERIOD_MS
    idle = board_time_when(target, released, t_cmd, early, step_ms=1000.0)
    if idle is None:
        idle = board_time_when(target, released, t_cmd, AUTHORITY_IDLE_MS + 3 * CONTROL_PERIOD_MS)
    if idle is None:
        idle = board_time_when(target, released, t_cmd, 3 * AUTHORITY_IDLE_MS, step_ms=1000.0)
    assert idle is not None, "authority still held 90 s after the last command"
    measure("last command -> authority idle release", idle, AUTHORITY_IDLE_MS, "ms",
            CONTROL_PERIOD_MS)
    assert AUTHORITY_IDLE_MS - CONTROL_PERIOD_MS <= idle <= AUTHORITY_IDLE_MS + CONTROL_PERIOD_MS
    reply = operator2.velocity(0.2)
    assert reply.result == ResultCode.ACCEPTED and reply.flags & ReplyFlag.HOLDS_AUTHORITY


@pytest.mark.req("NET-AUTH")
def test_soft_stop_from_a_non_holder_is_obeyed(target: Any, operator: Any,
                                               operator2: Any) -> None:
    operator.velocity(0.3)
    target.wait(20)
    assert drive(target) > 0
    assert operator2.soft_stop().result == ResultCode.ACCEPTED
    target.wait(20)
    assert drive(target) == 0 and state(target) == "SAFETY_ESTOPPED"


@pytest.mark.req("NET-ALLOWLIST")
def test_unlisted_identity_never_claims_authority(target: Any, unlisted: Any,
                                                  operator: Any) -> None:
    reply = unlisted.velocity(0.3)
    assert reply.result == ResultCode.NOT_OPERATOR
    assert unlisted.set_speed_limit(0.5).result == ResultCode.NOT_OPERATOR
    target.wait(20)
    assert drive(target) == 0
    assert operator.velocity(0.3).result == ResultCode.ACCEPTED  # a listed one claims


@pytest.mark.req("NET-ALLOWLIST")
@pytest.mark.req("NET-UDP")
def test_plaintext_peer_without_allowlist_may_claim(plain: tuple[Any, Any]) -> None:
    _emu, sock = plain
    reply = sock.velocity(0.2)
    assert reply is not None and reply.result == ResultCode.ACCEPTED


# -- NET-UDP ---------------------------------------------------------------------------------

@pytest.mark.req("NET-UDP")
def test_plaintext_datagrams_are_dropped_by_default(target: Any) -> None:
    from rig.pytest_plugin.links import PlaintextControl

    before = target.actions.counters()["net"]["plaintext.dropped_disabled"]
    sock = PlaintextControl(target.info.host, target.info.command_port, timeout_s=0.5)
    try:
        assert sock.velocity(0.5) is None
    finally:
        sock.close()
    target.wait(20)
    assert drive(target) == 0
    assert target.actions.counters()["net"]["plaintext.dropped_disabled"] == before + 1


@pytest.mark.req("NET-UDP")
def test_telemetry_arrives_on_the_telemetry_port_at_20_hz(target: Any, telemetry: Any,
                                                          measure: Any) -> None:
    # the network host polls the stream every 5 ms of wall time: give it a look at each
    # 10 ms board step, then count what 1000 ms of board time produced
    telemetry.drain()
    got = 0
    for _ in range(100):
        target.wait(10)
        time.sleep(0.007)
        while telemetry.receive(timeout_s=0.0005) is not None:
            got += 1
    rate = got / 1.0
    measure("telemetry datagrams per second of board time", rate, 20, "Hz", 2)
    assert 18 <= rate <= 22


@pytest.mark.req("NET-UDP")
@pytest.mark.req("SAFE-ESTOP")
def test_plaintext_commands_are_still_safety_limited(plain: tuple[Any, Any]) -> None:
    emu, sock = plain
    reply = sock.velocity(3.0)
    assert reply is not None and reply.result == ResultCode.CLAMPED
    emu.actions.estop_press()
    emu.wait(80)
    reply = sock.velocity(0.3)
    assert reply is not None and reply.result == ResultCode.ESTOPPED
    emu.wait(20)
    assert drive(emu) == 0
    emu.actions.estop_release()
