"""NET-UROS, NET-DTLS, NET-AUTH, NET-ALLOWLIST, NET-UDP: what each channel offers and what it
refuses, black box over the UART, DTLS and UDP."""

from __future__ import annotations

import socket
import time
from typing import Any

import pytest

from firmware_ref.net.control_proto import ReplyFlag, ResultCode
from rig.links.dtls_client import Credential, DtlsControlClient, DtlsLinkError
from suites.board_timing import (
    board_now_us,
    board_tolerance_ms,
    next_telemetry,
    reply_state,
    stepped,
    stepped_when,
    telemetry_until,
)
from suites.conftest import (
    CONTROL_PERIOD_MS,
    UART_DEADLINE_S,
    board_state,
    drive,
    driven,
    timing_slack_ms,
    wait_until,
)

AUTHORITY_IDLE_MS = 30_000.0
CMD_VEL_TIMEOUT_S = 0.5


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


def _until_senses(board: Any, want_driven: bool) -> None:
    """Let board time pass (5 ms at a time) until the senses read ``want_driven``: a /cmd_vel
    sample crosses a real pty, so how long it takes depends on the host's load."""
    deadline = time.monotonic() + UART_DEADLINE_S
    while driven(board) != want_driven:
        assert time.monotonic() < deadline, (
            f"the motors were not seen {'driven' if want_driven else 'stopped'} "
            f"{UART_DEADLINE_S:g} s after the /cmd_vel sample")
        board.wait(5)


@pytest.mark.req("NET-UROS")
@pytest.mark.needs("instruments")
def test_uros_cmd_vel_drives_and_a_non_finite_one_stops(board: Any, uros: Any) -> None:
    uros.cmd_vel(0.3, 0.0, 0.0)
    _until_senses(board, True)
    # well inside the 500 ms command timeout: only the NaN sample can stop them this soon
    uros.cmd_vel(float("nan"), 0.0, 0.0)
    t_nan = time.monotonic()
    _until_senses(board, False)
    if not stepped(board):
        assert time.monotonic() - t_nan < CMD_VEL_TIMEOUT_S, "stopped only by the timeout"


@pytest.mark.req("NET-UROS")
@pytest.mark.needs("fault:uart")
def test_uros_link_survives_bit_errors(board: Any, uros: Any, faults: Any) -> None:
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
def test_dtls_non_gcm_cipher_suites_are_refused(board: Any, credentials: Any,
                                                cipher: str) -> None:
    cred = credentials.choose("op-alice")
    client = DtlsControlClient(board.info.host, board.info.dtls_port, cred,
                               ciphers=(cipher,), timeout_s=1.5)
    try:
        with pytest.raises(DtlsLinkError):
            client.connect()
    finally:
        client.close()


@pytest.mark.req("NET-DTLS")
@pytest.mark.parametrize("who", ["unknown identity", "wrong key"])
@pytest.mark.needs("instruments")
def test_dtls_unknown_identity_or_wrong_key_gets_no_session(board: Any, credentials: Any,
                                                            who: str) -> None:
    good = credentials.choose("op-alice")
    cred = (Credential("op-mallory", b"m" * 32, "operator") if who == "unknown identity"
            else Credential(good.identity, bytes(32), "operator"))
    client = DtlsControlClient(board.info.host, board.info.dtls_port, cred, timeout_s=1.5)
    try:
        with pytest.raises(DtlsLinkError):
            client.connect()
    finally:
        client.close()
    board.wait(20)
    assert not driven(board)


@pytest.mark.req("NET-DTLS")
@pytest.mark.needs("firmware_internals")  # "no state kept" is read from the network counters
def test_dtls_client_hello_without_cookie_gets_hello_verify_and_no_state(board: Any) -> None:
    before = board.actions.counters()["net"]
    # a minimal DTLS 1.2 ClientHello record (no cookie): the server must answer with a
    # HelloVerifyRequest and keep nothing for this peer
    body = (b"\xfe\xfd" + bytes(32) + b"\x00" + b"\x00" + b"\x00\x02\x00\xa8" + b"\x01\x00")
    hs = b"\x01" + len(body).to_bytes(3, "big") + b"\x00\x00" + b"\x00\x00\x00" + \
        len(body).to_bytes(3, "big") + body
    record = b"\x16\xfe\xff" + bytes(8) + len(hs).to_bytes(2, "big") + hs
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(2.0)
        sock.sendto(record, (board.info.host, board.info.dtls_port))
        answer = sock.recv(2048)
    assert answer[0] == 0x16 and answer[13] == 3  # handshake record, HelloVerifyRequest
    after = board.actions.counters()["net"]
    assert after["dtls.hello_verify_sent"] == before["dtls.hello_verify_sent"] + 1
    assert after["dtls.sessions"] == before["dtls.sessions"]
    assert after["dtls.handshakes_in_progress"] == before["dtls.handshakes_in_progress"]


@pytest.mark.req("NET-DTLS")
@pytest.mark.req("NET-AUTH")
def test_dtls_reconnect_within_60_s_resumes_and_keeps_authority(board: Any, dtls: Any,
                                                               operator2: Any) -> None:
    first = dtls(identity="op-alice")
    assert first.velocity(0.2).flags & ReplyFlag.HOLDS_AUTHORITY
    first.close()
    board.wait(5000)
    again = dtls(identity="op-alice")
    reply = again.velocity(0.2)
    assert reply.result == ResultCode.ACCEPTED
    assert reply.flags & ReplyFlag.RESUMED and reply.flags & ReplyFlag.HOLDS_AUTHORITY
    assert operator2.velocity(0.2).result == ResultCode.NOT_AUTHORITY


# -- NET-AUTH / NET-ALLOWLIST ----------------------------------------------------------------

@pytest.mark.req("NET-AUTH")
@pytest.mark.needs("instruments")
def test_first_sender_claims_others_get_not_authority_and_telemetry_only(
    board: Any, operator: Any, operator2: Any
) -> None:
    reply = operator.velocity(0.3)
    assert reply.result == ResultCode.ACCEPTED and reply.flags & ReplyFlag.HOLDS_AUTHORITY
    board.wait(20)
    held = next_telemetry(board).motor_duty  # the board's own report of its duty
    assert driven(board) and any(abs(d) > 0 for d in held)
    other = operator2.velocity(1.0)
    assert other.result == ResultCode.NOT_AUTHORITY
    assert not other.flags & ReplyFlag.HOLDS_AUTHORITY
    board.wait(20)
    assert next_telemetry(board).motor_duty == pytest.approx(held)
    assert next_telemetry(board).authority_holder == "op-alice"
    seen = operator2.counters.telemetry
    # telemetry goes out at 20 Hz of board time; the plugin's wait drains the clients
    deadline = time.monotonic() + 30.0
    while operator2.counters.telemetry <= seen and time.monotonic() < deadline:
        board.wait(50)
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
def test_authority_is_released_after_30_s_idle(board: Any, operator: Any, operator2: Any,
                                               measure: Any) -> None:
    assert operator.velocity(0.2).flags & ReplyFlag.HOLDS_AUTHORITY
    if stepped(board):
        t_cmd = board_now_us(board)  # board time stands still between the reply and this read

        # the holder's pings do not count as commands, and each reply says whether it still
        # holds authority: probe with them every 1 s, then every 1 ms around the spec
        def released() -> bool:
            return not operator.ping(1).flags & ReplyFlag.HOLDS_AUTHORITY

        early = AUTHORITY_IDLE_MS - CONTROL_PERIOD_MS
        idle = stepped_when(board, released, t_cmd, early, step_ms=1000.0)
        assert idle is None, f"authority released {idle} ms after the last command"
        idle = stepped_when(board, released, t_cmd, AUTHORITY_IDLE_MS + 3 * CONTROL_PERIOD_MS)
        tol = CONTROL_PERIOD_MS
    else:
        # the board's telemetry names the holder and the age of its last command: the first
        # datagram with nobody holding carries how long authority was idle
        edge = telemetry_until(board, lambda m: not m.authority_holder,
                               timeout_s=3 * AUTHORITY_IDLE_MS / 1000)
        assert edge.before is not None and edge.before.authority_holder == "op-alice"
        assert edge.before.last_cmd_age_ms < AUTHORITY_IDLE_MS + CONTROL_PERIOD_MS
        idle = float(edge.after.last_cmd_age_ms)
        tol = board_tolerance_ms(board, CONTROL_PERIOD_MS)
    assert idle is not None, "authority still held 30 s after the last command"
    measure("last command -> authority idle release", idle, AUTHORITY_IDLE_MS, "ms", tol)
    assert AUTHORITY_IDLE_MS - CONTROL_PERIOD_MS <= idle <= AUTHORITY_IDLE_MS + tol
    assert not operator.ping(1).flags & ReplyFlag.HOLDS_AUTHORITY
    reply = operator2.velocity(0.2)
    assert reply.result == ResultCode.ACCEPTED and reply.flags & ReplyFlag.HOLDS_AUTHORITY


@pytest.mark.req("NET-AUTH")
@pytest.mark.needs("instruments")
def test_soft_stop_from_a_non_holder_is_obeyed(board: Any, operator: Any,
                                               operator2: Any) -> None:
    operator.velocity(0.3)
    board.wait(20)
    assert driven(board)
    assert operator2.soft_stop().result == ResultCode.ACCEPTED
    board.wait(20)
    assert not driven(board) and reply_state(operator) == "SAFETY_ESTOPPED"


@pytest.mark.req("NET-ALLOWLIST")
@pytest.mark.needs("instruments")
def test_unlisted_identity_never_claims_authority(board: Any, unlisted: Any,
                                                  operator: Any) -> None:
    reply = unlisted.velocity(0.3)
    assert reply.result == ResultCode.NOT_OPERATOR
    assert unlisted.set_speed_limit(0.5).result == ResultCode.NOT_OPERATOR
    board.wait(20)
    assert not driven(board)
    assert operator.velocity(0.3).result == ResultCode.ACCEPTED  # a listed one claims
    board.wait(20)
    assert driven(board)  # and the same senses see its drive


@pytest.mark.req("NET-ALLOWLIST")
@pytest.mark.req("NET-UDP")
def test_plaintext_peer_without_allowlist_may_claim(plain: tuple[Any, Any]) -> None:
    _emu, sock = plain
    reply = sock.velocity(0.2)
    assert reply is not None and reply.result == ResultCode.ACCEPTED


# -- NET-UDP ---------------------------------------------------------------------------------

@pytest.mark.req("NET-UDP")
@pytest.mark.needs("instruments")
def test_plaintext_datagrams_are_dropped_by_default(board: Any) -> None:
    from rig.pytest_plugin.links import PlaintextControl

    before = next_telemetry(board)
    sock = PlaintextControl(board.info.host, board.info.command_port, timeout_s=0.5)
    try:
        assert sock.velocity(0.5) is None  # no reply at all
    finally:
        sock.close()
    board.wait(20)
    assert not driven(board)
    # dropped unread: the board counted no command of any kind (its telemetry's counters)
    after = next_telemetry(board)
    assert (after.cmds_accepted, after.cmds_clamped, after.cmds_refused) == (
        before.cmds_accepted, before.cmds_clamped, before.cmds_refused)


@pytest.mark.req("NET-UDP")
def test_telemetry_arrives_on_the_telemetry_port_at_20_hz(board: Any, telemetry: Any,
                                                          measure: Any) -> None:
    # the rate is counted against the board's own clock (each datagram's uptime_us), so it is
    # the same figure on a stepped emulator and on a board on the wall clock, where the host's
    # sleeps between reads would otherwise count as board time. The network host polls the
    # stream every 5 ms of wall time: give it a look at each 10 ms board step.
    telemetry.drain()
    stamps: list[int] = []
    for _ in range(400):  # bounded: 4 s of board time at most
        board.wait(10)
        time.sleep(0.007)
        while (message := telemetry.receive(timeout_s=0.0005)) is not None:
            stamps.append(int(message.uptime_us))
        if len(stamps) > 1 and stamps[-1] - stamps[0] >= 1_000_000:
            break
    assert len(stamps) > 1, "no telemetry arrived"
    span_s = (stamps[-1] - stamps[0]) / 1e6
    rate = (len(stamps) - 1) / span_s
    measure("telemetry datagrams per second of board time", rate, 20, "Hz", 2)
    assert 18 <= rate <= 22


@pytest.mark.req("NET-UDP")
@pytest.mark.req("SAFE-ESTOP")
def test_plaintext_commands_are_still_safety_limited(plain: tuple[Any, Any]) -> None:
    emu, sock = plain
    reply = sock.velocity(3.0)
    assert reply is not None and reply.result == ResultCode.CLAMPED
    emu.actions.estop_press()
    # the board's telemetry, not a wait: a busy real-clock host may read it late
    pressed = wait_until(emu, lambda: board_state(emu) == "SAFETY_ESTOPPED",
                         200 + timing_slack_ms(emu), step_ms=5.0)
    assert pressed is not None, "the board never reported SAFETY_ESTOPPED after the press"
    reply = sock.velocity(0.3)
    assert reply is not None and reply.result == ResultCode.ESTOPPED
    emu.wait(20)
    assert drive(emu) == 0
    emu.actions.estop_release()
    emu.wait(100)  # past the debounce: the next test's power cycle boots with the button up
