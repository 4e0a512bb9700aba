"""Turns one decoded control request into a ControlTarget call and a reply, for every channel.

DTLS and plaintext UDP share this code, so authority, the allow-list, replay checks and the
firmware's safety rules apply identically whichever port a command came in on. It knows
nothing of transport: callers pass the session key, the authenticated identity and the bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_ref.net import control_proto as cp
from firmware_ref.net.authority import AuthorityDecision, AuthorityManager
from firmware_ref.net.control_interface import ControlTarget, TestHookTarget


@dataclass
class DispatchCounters:
    requests: int = 0
    malformed: int = 0
    oversized: int = 0
    unsupported: int = 0
    replayed: int = 0
    refused_authority: int = 0
    target_calls: int = 0

    @property
    def dropped(self) -> int:
        return self.malformed + self.oversized + self.unsupported + self.replayed


@dataclass
class ReplayWindow:
    """Per-session request ids must increase; a repeat or an older id is a replay.

    Reordered datagrams count as replays too: a late motor command is stale anyway."""

    last_seq: int = -1

    def accept(self, seq: int) -> bool:
        if seq <= self.last_seq:
            return False
        self.last_seq = seq
        return True


class ControlDispatcher:
    """Applies the authority model, then the firmware, to requests from any channel."""

    def __init__(self, target: ControlTarget, authority: AuthorityManager) -> None:
        self.target = target
        self.authority = authority
        self.counters = DispatchCounters()

    def handle_datagram(
        self,
        payload: bytes,
        *,
        session: str,
        identity: str,
        replay: ReplayWindow,
        source: str,
        resumed: bool = False,
    ) -> bytes:
        """Decode ``payload`` and return the encoded reply (every request gets one)."""
        self.counters.requests += 1
        if len(payload) > cp.MAX_DATAGRAM_SIZE:
            self.counters.oversized += 1
            header = cp.peek_header(payload)
            req_type, seq = header if header is not None else (0, 0)
            return self._reply(seq, req_type, cp.ResultCode.MALFORMED, session, resumed)
        try:
            request = cp.decode_request(payload)
        except cp.UnsupportedVersion as exc:
            self.counters.unsupported += 1
            return self._error_reply(exc, cp.ResultCode.UNSUPPORTED_VERSION, session, resumed)
        except cp.UnknownMessageType as exc:
            self.counters.unsupported += 1
            return self._error_reply(exc, cp.ResultCode.UNSUPPORTED_TYPE, session, resumed)
        except cp.ControlProtocolError as exc:
            self.counters.malformed += 1
            return self._error_reply(exc, cp.ResultCode.MALFORMED, session, resumed)
        if not replay.accept(request.seq):
            self.counters.replayed += 1
            return self._reply(request.seq, request.TYPE, cp.ResultCode.REPLAYED, session, resumed)
        result, token = self.handle_request(
            request, session=session, identity=identity, source=source
        )
        return self._reply(request.seq, request.TYPE, result, session, resumed, token)

    def handle_request(
        self, request: cp.Request, *, session: str, identity: str, source: str
    ) -> tuple[cp.ResultCode, int]:
        """(result, ping token) for one request that passed decoding and replay checks."""
        target = self.target
        match request:
            case cp.Ping():
                return cp.ResultCode.ACCEPTED, request.token
            case cp.SoftStop():
                # stopping is always allowed: it can only make the robot safer
                self.counters.target_calls += 1
                return target.soft_stop(source), 0
            case cp.Release():
                ok = self.authority.release(session)
                return (cp.ResultCode.ACCEPTED if ok else cp.ResultCode.NOT_AUTHORITY), 0
            case cp.TestHook() if source.startswith("udp:"):
                # test hooks only over an authenticated channel, never plaintext
                return cp.ResultCode.REFUSED, 0
        if isinstance(request, cp.RecoveryRequest):
            # not authority-bearing: only the holder may ask while authority is held, but a
            # request (refused or not) never makes its sender the holder
            decision = self.authority.permit(session, identity)
        else:
            decision = self.authority.request(session, identity)
        if decision is AuthorityDecision.NOT_OPERATOR:
            self.counters.refused_authority += 1
            return cp.ResultCode.NOT_OPERATOR, 0
        if decision is AuthorityDecision.NOT_AUTHORITY:
            self.counters.refused_authority += 1
            return cp.ResultCode.NOT_AUTHORITY, 0
        self.counters.target_calls += 1
        match request:
            case cp.Velocity():
                return target.cmd_vel(source, request.vx_mps, request.vy_mps, request.wz_radps), 0
            case cp.RecoveryRequest():
                return target.request_reset(source), 0
            case cp.RecoveryConfirm():
                return target.confirm_reset(source), 0
            case cp.SetSpeedLimit():
                return target.set_speed_limit(source, request.speed_limit_mps), 0
            case cp.TestHook():
                # authority-bearing: only the session driving the robot may fault it
                if not isinstance(target, TestHookTarget):
                    return cp.ResultCode.NOT_ENABLED, 0
                return target.test_hook(source, int(request.hook), request.arg), 0
        raise AssertionError(request)  # pragma: no cover - every request type is matched

    def _error_reply(
        self, exc: cp.ControlProtocolError, result: cp.ResultCode, session: str, resumed: bool
    ) -> bytes:
        return self._reply(exc.seq or 0, exc.msg_type or 0, result, session, resumed)

    def _reply(
        self,
        seq: int,
        request_type: int,
        result: cp.ResultCode,
        session: str,
        resumed: bool,
        token: int = 0,
    ) -> bytes:
        status = self.target.status()
        flags = cp.ReplyFlag.NONE
        if self.authority.holds(session):
            flags |= cp.ReplyFlag.HOLDS_AUTHORITY
        if resumed:
            flags |= cp.ReplyFlag.RESUMED
        limit = status.speed_limit_mps if abs(status.speed_limit_mps) < 3.0e38 else 0.0
        return cp.encode(
            cp.Reply(seq, request_type & 0xFF, result, flags, status.state, limit, token)
        )
