"""Plaintext port 8888 and telemetry 9999, sans-I/O, through the whole NetStack (NET-UDP)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from net_fakes import FakeTarget

from firmware_ref.hal import US_PER_MS, US_PER_S, SteppedClock
from firmware_ref.net import control_proto as cp
from firmware_ref.net.authority import AuthorityConfig
from firmware_ref.net.stack import NetConfig, NetStack
from firmware_ref.net.udp_plain import decode_telemetry

PEER = ("127.0.0.1", 50000)


def stack(allow: bool, **kw: object) -> tuple[SteppedClock, FakeTarget, NetStack]:
    clock = SteppedClock()
    target = FakeTarget()
    config = NetConfig(allow_plaintext_ctrl=allow, **kw)  # type: ignore[arg-type]
    return clock, target, NetStack(clock, target, None, config)


def reply(out: list[tuple[tuple[str, int], bytes]]) -> cp.Reply:
    assert len(out) == 1
    assert out[0][0] == PEER
    message = cp.decode(out[0][1])
    assert isinstance(message, cp.Reply)
    return message


@pytest.mark.req("NET-UDP")
def test_plaintext_commands_are_dropped_and_counted_by_default() -> None:
    _, target, net = stack(allow=False)
    messages: list[cp.Request] = [cp.Velocity(1, 0.3, 0, 0), cp.SoftStop(2), cp.Ping(3)]
    for seq, msg in enumerate(messages, 1):
        assert net.command_datagram(PEER, cp.encode(msg)) == [], seq
    assert net.command_datagram(PEER, b"garbage") == []
    assert target.calls == []
    assert net.plaintext.counters.dropped_disabled == 4
    assert net.counters()["plaintext.dropped_disabled"] == 4
    assert net.datagrams_dropped == 4


@pytest.mark.req("NET-UDP")
@pytest.mark.req("SAFE-CLAMP")
def test_enabled_plaintext_goes_through_the_same_target_and_is_clamped() -> None:
    _, target, net = stack(allow=True)
    r = reply(net.command_datagram(PEER, cp.encode(cp.Velocity(1, 3.0, 0.0, 0.0))))
    assert r.result is cp.ResultCode.CLAMPED
    assert r.flags & cp.ReplyFlag.HOLDS_AUTHORITY
    assert target.calls == [("cmd_vel", "udp:127.0.0.1:50000", 3.0, 0.0, 0.0)]
    r = reply(net.command_datagram(PEER, cp.encode(cp.Velocity(2, 0.2, 0.1, 0.0))))
    assert r.result is cp.ResultCode.ACCEPTED


@pytest.mark.req("NET-UDP")
@pytest.mark.req("SAFE-CLAMP")
def test_plaintext_speed_limit_above_the_cap_is_refused_by_the_target() -> None:
    _, target, net = stack(allow=True)
    r = reply(net.command_datagram(PEER, cp.encode(cp.SetSpeedLimit(1, 1.5))))
    assert r.result is cp.ResultCode.REFUSED_ABOVE_CAP
    assert target.speed_limit_mps == 1.0
    assert r.speed_limit_mps == 1.0


@pytest.mark.req("NET-UDP")
def test_enabled_plaintext_still_obeys_the_authority_model() -> None:
    _, target, net = stack(allow=True)
    other = ("127.0.0.1", 50001)
    reply(net.command_datagram(PEER, cp.encode(cp.Velocity(1, 0.1, 0, 0))))
    out = net.command_datagram(other, cp.encode(cp.Velocity(1, 0.1, 0, 0)))
    message = cp.decode(out[0][1])
    assert isinstance(message, cp.Reply)
    assert message.result is cp.ResultCode.NOT_AUTHORITY
    assert len(target.calls) == 1


@pytest.mark.req("NET-ALLOWLIST")
def test_plaintext_peers_are_never_operators_when_an_allowlist_exists() -> None:
    _, target, net = stack(
        allow=True, authority=AuthorityConfig(allowlist=frozenset({"operator-alice"}))
    )
    r = reply(net.command_datagram(PEER, cp.encode(cp.Velocity(1, 0.1, 0, 0))))
    assert r.result is cp.ResultCode.NOT_OPERATOR
    assert target.calls == []


@pytest.mark.req("NET-UDP")
def test_replayed_plaintext_requests_are_refused_without_calling_the_target() -> None:
    _, target, net = stack(allow=True)
    datagram = cp.encode(cp.Velocity(5, 0.1, 0, 0))
    reply(net.command_datagram(PEER, datagram))
    r = reply(net.command_datagram(PEER, datagram))
    assert r.result is cp.ResultCode.REPLAYED
    r = reply(net.command_datagram(PEER, cp.encode(cp.Velocity(4, 0.1, 0, 0))))
    assert r.result is cp.ResultCode.REPLAYED
    assert len(target.calls) == 1
    assert net.dispatcher.counters.replayed == 2


@pytest.mark.req("NET-UDP")
@pytest.mark.parametrize(
    ("datagram", "result"),
    [
        (b"\x00", cp.ResultCode.MALFORMED),
        (cp.encode(cp.Velocity(1, 0, 0, 0))[:-1], cp.ResultCode.MALFORMED),
        (cp.encode(cp.Velocity(1, 0, 0, 0)) + b"\x00", cp.ResultCode.MALFORMED),
        (b"RC\x09\x01" + bytes(16), cp.ResultCode.UNSUPPORTED_VERSION),
        (b"RC\x01\x42" + bytes(4), cp.ResultCode.UNSUPPORTED_TYPE),
        (cp.encode(cp.Velocity(1, 0, 0, 0)) + bytes(2000), cp.ResultCode.MALFORMED),
        (cp.encode(cp.Reply(1, 1, cp.ResultCode.ACCEPTED)), cp.ResultCode.MALFORMED),
    ],
)
def test_bad_plaintext_datagrams_get_a_reply_and_never_reach_the_target(
    datagram: bytes, result: cp.ResultCode
) -> None:
    _, target, net = stack(allow=True)
    assert reply(net.command_datagram(PEER, datagram)).result is result
    assert target.calls == []
    assert net.dispatcher.counters.dropped == 1


@given(st.binary(max_size=600))
@settings(max_examples=300, deadline=None)
def test_random_plaintext_never_crashes_and_only_valid_requests_reach_the_target(
    data: bytes,
) -> None:
    _, target, net = stack(allow=True)
    out = net.command_datagram(PEER, data)
    assert len(out) == 1
    try:
        cp.decode_request(data)
        valid = len(data) <= cp.MAX_DATAGRAM_SIZE
    except cp.ControlProtocolError:
        valid = False
    if not valid:
        assert target.calls == []


@pytest.mark.req("NET-UDP")
def test_udp_telemetry_is_produced_at_20_hz_without_drift() -> None:
    clock, _target, net = stack(allow=False)
    sent: list[int] = []
    for _ in range(1000):
        clock.advance_us(US_PER_MS)
        if net.poll().telemetry is not None:
            sent.append(clock.now_us())
    assert sent == [50 * US_PER_MS * k for k in range(1, 21)]
    t = decode_telemetry(net.telemetry_payload(7))
    assert t.seq == 7
    assert t.speed_limit_mps == 1.0
    assert t.state is cp.WireSafetyState.SAFETY_NORMAL
    assert not t.flags & cp.TelemetryFlag.PLAINTEXT_CTRL
    assert math.isnan(t.range_m)


def test_a_stalled_caller_gets_one_telemetry_not_a_burst() -> None:
    clock, _, net = stack(allow=False)
    clock.advance_us(US_PER_S)
    assert net.poll().telemetry is not None
    assert net.poll().telemetry is None
    assert net.telemetry.next_deadline_us() == US_PER_S + 50 * US_PER_MS


def test_udp_telemetry_numbers_its_own_datagrams() -> None:
    clock, _, net = stack(allow=True)
    seqs = []
    payload = b""
    for _ in range(3):
        clock.advance_us(50 * US_PER_MS)
        polled = net.poll().telemetry
        assert polled is not None
        payload = polled
        seqs.append(decode_telemetry(payload).seq)
    assert seqs == [1, 2, 3]
    assert decode_telemetry(payload).flags & cp.TelemetryFlag.PLAINTEXT_CTRL


def test_decode_telemetry_refuses_other_messages() -> None:
    with pytest.raises(cp.MalformedMessage, match="TELEMETRY"):
        decode_telemetry(cp.encode(cp.Ping(1)))


def test_unprovisioned_stack_drops_dtls_and_counts() -> None:
    _, _target, net = stack(allow=False)
    assert net.dtls is None
    assert net.dtls_datagram(PEER, b"\x16\xfe\xfd" + bytes(20)) == []
    assert net.counters()["dtls.dropped_unprovisioned"] == 1
    with pytest.raises(ValueError, match="provision"):
        net.provision({})


def test_config_follows_the_firmware_options_and_nvs_allowlist() -> None:
    from firmware_ref.config import FirmwareConfig
    from firmware_ref.settings import PersistedSettings, PskIdentity

    config = FirmwareConfig().replace(
        allow_plaintext_ctrl=True,
        authority_idle_timeout_us=5 * US_PER_S,
        dtls_max_sessions=3,
        dtls_resume_window_us=7 * US_PER_S,
        telemetry_rate_hz=25,
    )
    net_config = NetConfig.from_firmware(config, ("operator-alice",))
    assert net_config.allow_plaintext_ctrl
    assert net_config.authority == AuthorityConfig(
        5 * US_PER_S, 7 * US_PER_S, frozenset({"operator-alice"})
    )
    assert net_config.dtls.max_sessions == 3 and net_config.dtls.max_handshakes == 2
    assert net_config.dtls.telemetry_period_us == net_config.udp_telemetry_period_us == 40_000

    clock, target = SteppedClock(), FakeTarget()
    unprovisioned = NetStack.for_firmware(clock, target, PersistedSettings(), FirmwareConfig())
    assert unprovisioned.dtls is None
    settings = PersistedSettings(robot_psk=PskIdentity("robot-AABBCCDDEEFF", bytes(16)))
    provisioned = NetStack.for_firmware(clock, target, settings, FirmwareConfig())
    assert provisioned.dtls is not None
    assert provisioned.authority.config.allowlist is None
