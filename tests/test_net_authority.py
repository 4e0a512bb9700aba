"""The one-holder authority model on a stepped clock (NET-AUTH, NET-ALLOWLIST)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.hal import US_PER_S, SteppedClock
from firmware_ref.net.authority import (
    AuthorityConfig,
    AuthorityDecision,
    AuthorityManager,
    ReleaseCause,
)

A, B = "operator-alice", "operator-bob"


def manager(**config: object) -> tuple[SteppedClock, AuthorityManager]:
    clock = SteppedClock()
    return clock, AuthorityManager(clock, AuthorityConfig(**config))  # type: ignore[arg-type]


@pytest.mark.req("NET-AUTH")
def test_first_sender_claims_and_the_second_is_refused() -> None:
    _, auth = manager()
    assert auth.request("s1", A) is AuthorityDecision.CLAIMED
    assert auth.request("s2", B) is AuthorityDecision.NOT_AUTHORITY
    assert auth.request("s1", A) is AuthorityDecision.HELD
    assert auth.holder_identity() == A
    assert auth.counters.claims == 1
    assert auth.counters.refused_not_authority == 1


@pytest.mark.req("NET-AUTH")
def test_idle_release_happens_exactly_at_the_timeout() -> None:
    clock, auth = manager(idle_timeout_us=30 * US_PER_S)
    auth.request("s1", A)
    clock.advance_us(10 * US_PER_S)
    auth.request("s1", A)  # a command restarts the idle timer
    assert auth.next_deadline_us() == 40 * US_PER_S
    clock.set_us(40 * US_PER_S - 1)
    assert auth.request("s2", B) is AuthorityDecision.NOT_AUTHORITY
    clock.set_us(40 * US_PER_S)
    assert auth.poll() is ReleaseCause.IDLE
    assert auth.holder is None
    assert auth.request("s2", B) is AuthorityDecision.CLAIMED
    assert auth.counters.released_idle == 1


@pytest.mark.req("NET-AUTH")
def test_idle_timeout_is_configurable() -> None:
    clock, auth = manager(idle_timeout_us=2 * US_PER_S)
    auth.request("s1", A)
    clock.set_us(2 * US_PER_S)
    assert auth.request("s2", B) is AuthorityDecision.CLAIMED
    with pytest.raises(ValueError, match="positive"):
        AuthorityConfig(idle_timeout_us=0)


@pytest.mark.req("NET-AUTH")
def test_refused_requests_do_not_keep_the_holder_alive() -> None:
    clock, auth = manager(idle_timeout_us=30 * US_PER_S)
    auth.request("s1", A)
    for _ in range(29):
        clock.advance_us(US_PER_S)
        auth.request("s2", B)
    clock.advance_us(US_PER_S)
    assert auth.request("s2", B) is AuthorityDecision.CLAIMED


@pytest.mark.req("NET-AUTH")
def test_explicit_release_then_transfer_to_the_next_sender() -> None:
    _, auth = manager()
    auth.request("s1", A)
    assert not auth.release("s2")  # only the holder can release
    assert auth.holder_identity() == A
    assert auth.release("s1")
    assert auth.last_release is ReleaseCause.EXPLICIT
    assert auth.request("s2", B) is AuthorityDecision.CLAIMED
    assert auth.request("s1", A) is AuthorityDecision.NOT_AUTHORITY


@pytest.mark.req("NET-ALLOWLIST")
def test_allowlist_decides_who_may_claim() -> None:
    _, auth = manager(allowlist=frozenset({B}))
    assert auth.request("s1", A) is AuthorityDecision.NOT_OPERATOR
    assert auth.holder is None  # a refused identity never claims
    assert auth.request("s2", B) is AuthorityDecision.CLAIMED
    assert auth.counters.refused_not_operator == 1


@pytest.mark.req("NET-ALLOWLIST")
def test_empty_allowlist_refuses_everyone_and_none_allows_all() -> None:
    _, closed = manager(allowlist=frozenset())
    assert closed.request("s1", A) is AuthorityDecision.NOT_OPERATOR
    _, open_ = manager(allowlist=None)
    assert open_.request("s1", "anyone-authenticated") is AuthorityDecision.CLAIMED


@pytest.mark.req("NET-DTLS")
def test_resume_within_the_window_keeps_authority() -> None:
    clock, auth = manager(idle_timeout_us=120 * US_PER_S, resume_window_us=60 * US_PER_S)
    auth.request("s1", A)
    auth.session_closed("s1")
    clock.advance_us(59 * US_PER_S)
    assert auth.request("s2", B) is AuthorityDecision.NOT_AUTHORITY  # reserved for A
    assert auth.session_opened("s3", A)
    assert auth.request("s3", A) is AuthorityDecision.HELD
    assert auth.counters.resumed == 1


@pytest.mark.req("NET-DTLS")
def test_resume_window_expires_exactly() -> None:
    clock, auth = manager(idle_timeout_us=120 * US_PER_S, resume_window_us=60 * US_PER_S)
    auth.request("s1", A)
    clock.set_us(5 * US_PER_S)
    auth.session_closed("s1")
    assert auth.next_deadline_us() == 65 * US_PER_S
    clock.set_us(65 * US_PER_S)
    assert not auth.session_opened("s3", A)
    assert auth.last_release is ReleaseCause.RESUME_EXPIRED
    assert auth.request("s2", B) is AuthorityDecision.CLAIMED


@pytest.mark.req("NET-AUTH")
def test_idle_timeout_runs_on_while_detached() -> None:
    clock, auth = manager(idle_timeout_us=30 * US_PER_S, resume_window_us=60 * US_PER_S)
    auth.request("s1", A)
    clock.set_us(20 * US_PER_S)
    auth.session_closed("s1")
    clock.set_us(30 * US_PER_S)
    assert not auth.session_opened("s2", A)
    assert auth.last_release is ReleaseCause.IDLE


def test_a_new_session_of_the_holder_takes_over_a_live_one() -> None:
    _, auth = manager()
    auth.request("old", A)
    assert auth.session_opened("new", A)
    assert auth.request("old", A) is AuthorityDecision.NOT_AUTHORITY
    assert auth.request("new", A) is AuthorityDecision.HELD
    assert not auth.session_opened("other", B)


@given(
    st.lists(
        st.tuples(
            st.sampled_from(["request", "release", "open", "close", "wait"]),
            st.sampled_from(["s1", "s2", "s3"]),
            st.sampled_from([A, B, "intruder"]),
            st.integers(0, 40 * US_PER_S),
        ),
        max_size=60,
    )
)
@settings(max_examples=300, deadline=None)
def test_at_most_one_holder_and_only_allowed_identities(
    steps: list[tuple[str, str, str, int]],
) -> None:
    clock, auth = manager(allowlist=frozenset({A, B}))
    for op, session, identity, dt in steps:
        if op == "request":
            decision = auth.request(session, identity)
            if decision.granted:
                assert auth.holds(session)
                assert identity != "intruder"
        elif op == "release":
            auth.release(session)
        elif op == "open":
            auth.session_opened(session, identity)
        elif op == "close":
            auth.session_closed(session)
        else:
            clock.advance_us(dt)
        holder = auth.holder
        if holder is not None:
            assert holder.identity in {A, B}
            assert clock.now_us() - holder.last_command_us < auth.config.idle_timeout_us
            assert sum(auth.holds(s) for s in ("s1", "s2", "s3")) <= 1
