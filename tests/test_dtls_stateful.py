"""A hypothesis state machine over the DTLS server + authority model: whatever sessions come and
go, whatever they send and however time moves, only one holder's commands reach the firmware."""

from __future__ import annotations

from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule
from net_fakes import OPERATOR_ID, OTHER_ID, ROBOT_ID, FakeTarget, MemoryClient, make_store

from firmware_ref.hal import US_PER_S, SteppedClock
from firmware_ref.net import control_proto as cp
from firmware_ref.net.authority import AuthorityConfig, AuthorityManager
from firmware_ref.net.dispatch import ControlDispatcher
from firmware_ref.net.dtls_server import DtlsServer, DtlsServerConfig

ALLOWED = frozenset({ROBOT_ID, OPERATOR_ID})  # OTHER_ID authenticates but may not claim
GRANTED = {cp.ResultCode.ACCEPTED, cp.ResultCode.CLAMPED}


class DtlsAuthorityMachine(RuleBasedStateMachine):
    @initialize()
    def boot(self) -> None:
        self.clock = SteppedClock()
        self.store = make_store()
        self.target = FakeTarget()
        self.authority = AuthorityManager(
            self.clock,
            AuthorityConfig(idle_timeout_us=30 * US_PER_S, resume_window_us=60 * US_PER_S,
                            allowlist=ALLOWED),
        )  # fmt: skip
        self.server = DtlsServer(
            self.store,
            self.clock,
            ControlDispatcher(self.target, self.authority),
            DtlsServerConfig(session_idle_timeout_us=45 * US_PER_S),
        )
        self.clients: list[MemoryClient] = []
        self.port = 30000

    def _live(self) -> list[MemoryClient]:
        addrs = {s.address for s in self.server.sessions() if s.established}
        return [c for c in self.clients if c.addr in addrs]

    @rule(identity=st.sampled_from([ROBOT_ID, OPERATOR_ID, OTHER_ID]))
    def connect(self, identity: str) -> None:
        if self.server.per_client_state_count >= 4:
            return
        self.port += 1
        c = MemoryClient(self.server, identity, self.store[identity], ("127.0.0.1", self.port))
        c.handshake()
        self.clients.append(c)

    def _pick(self, index: int) -> MemoryClient | None:
        live = self._live()
        return live[index % len(live)] if live else None

    @rule(index=st.integers(0, 7), vx=st.floats(-3, 3))
    def velocity(self, index: int, vx: float) -> None:
        c = self._pick(index)
        if c is None:
            return
        identity = c.identity
        calls = len(self.target.calls)
        reply = c.velocity(vx)
        if reply.result in GRANTED:
            assert reply.flags & cp.ReplyFlag.HOLDS_AUTHORITY
            assert identity in ALLOWED
            assert self.authority.holder_identity() == identity
            assert len(self.target.calls) == calls + 1
        else:
            assert reply.result in (cp.ResultCode.NOT_AUTHORITY, cp.ResultCode.NOT_OPERATOR)
            assert len(self.target.calls) == calls  # refused requests never reach the firmware
            if identity not in ALLOWED:
                assert reply.result is cp.ResultCode.NOT_OPERATOR

    @rule(index=st.integers(0, 7))
    def release(self, index: int) -> None:
        c = self._pick(index)
        if c is None:
            return
        (info,) = [s for s in self.server.sessions() if s.address == c.addr]
        held = info.holds_authority
        reply = c.request(cp.Release(c.next_seq()))
        assert (reply.result is cp.ResultCode.ACCEPTED) == held

    @rule(index=st.integers(0, 7))
    def soft_stop(self, index: int) -> None:
        c = self._pick(index)
        if c is None:
            return
        assert c.request(cp.SoftStop(c.next_seq())).result is cp.ResultCode.ACCEPTED

    @rule(index=st.integers(0, 7))
    def close(self, index: int) -> None:
        c = self._pick(index)
        if c is None:
            return
        c.buffer.shutdown()
        c._send_pending()

    @rule(seconds=st.integers(0, 40))
    def wait(self, seconds: int) -> None:
        self.clock.advance_us(seconds * US_PER_S)
        self.server.poll()

    @invariant()
    def one_holder_at_most(self) -> None:
        if not hasattr(self, "server"):
            return
        holders = [s for s in self.server.sessions() if s.holds_authority]
        assert len(holders) <= 1
        holder = self.authority.holder
        if holder is not None:
            assert holder.identity in ALLOWED
            assert self.clock.now_us() - holder.last_command_us < 30 * US_PER_S
        assert self.server.per_client_state_count <= 4


DtlsAuthorityMachine.TestCase.settings = settings(
    max_examples=60, stateful_step_count=30, deadline=None
)
test_dtls_authority_state_machine = DtlsAuthorityMachine.TestCase
