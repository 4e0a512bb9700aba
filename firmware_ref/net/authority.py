"""The one-holder authority model of the control channels (NET-AUTH, NET-ALLOWLIST).

Pure bookkeeping over the injected clock: who may send motor commands right now. It knows
nothing of DTLS, sockets or the safety core; channels call it with a session key and the
authenticated PSK identity before they pass a command on.

Rules (docs/control-protocol.md, "Authority"):

* Claim: the first authority-bearing request (velocity, recovery confirm, speed-limit set)
  from an identity that may claim, while nobody holds authority, makes that session the holder.
  A recovery request is checked but never claims (:meth:`AuthorityManager.permit`).
* Only the holder's authority-bearing requests pass; others get NOT_AUTHORITY. An identity
  outside a configured allow-list gets NOT_OPERATOR and never claims.
* Release: explicitly by the holder, or after ``idle_timeout_us`` without an authority-bearing
  request from the holder (pings do not count: an idle operator must not pin the robot).
* Transfer: there is no hand-over message; the holder releases and the next session that sends
  a command claims. This keeps a single, race-free rule: authority only moves when it is free.
* Resume: python-mbedtls 2.10 has no server-side session cache, so resumption is done here, at
  the control-session level. When the holder's DTLS session ends (closed, expired, replaced),
  authority stays reserved for the same identity for ``resume_window_us``; a new session
  authenticated with that identity inside the window takes the authority back. A new session of
  the holder's identity also takes over from a still-open old one (a restarted client on a new
  port). The idle timeout keeps running meanwhile, whichever ends first frees authority.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from firmware_ref.hal import US_PER_S, Clock

DEFAULT_AUTHORITY_IDLE_TIMEOUT_US = 30 * US_PER_S
DEFAULT_RESUME_WINDOW_US = 60 * US_PER_S


class AuthorityDecision(enum.Enum):
    HELD = "held"  # the session already held authority
    CLAIMED = "claimed"  # authority was free and this session now holds it
    NOT_AUTHORITY = "not_authority"  # somebody else holds (or has reserved) it
    NOT_OPERATOR = "not_operator"  # the identity is not on the allow-list
    FREE = "free"  # nobody holds authority and this (non-claiming) check took none

    @property
    def granted(self) -> bool:
        return self in (AuthorityDecision.HELD, AuthorityDecision.CLAIMED, AuthorityDecision.FREE)


class ReleaseCause(enum.Enum):
    EXPLICIT = "explicit"
    IDLE = "idle_timeout"
    RESUME_EXPIRED = "resume_window_expired"


@dataclass(frozen=True)
class AuthorityConfig:
    idle_timeout_us: int = DEFAULT_AUTHORITY_IDLE_TIMEOUT_US
    resume_window_us: int = DEFAULT_RESUME_WINDOW_US
    allowlist: frozenset[str] | None = None  # None: any authenticated identity may claim

    def __post_init__(self) -> None:
        if self.idle_timeout_us <= 0:
            raise ValueError(f"authority idle timeout must be positive, got {self.idle_timeout_us}")
        if self.resume_window_us < 0:
            raise ValueError(f"resume window cannot be negative, got {self.resume_window_us}")


@dataclass
class AuthorityHolder:
    identity: str
    session: str | None  # None while detached, waiting for a resume
    claimed_at_us: int
    last_command_us: int
    detached_at_us: int | None = None


@dataclass
class AuthorityCounters:
    claims: int = 0
    refused_not_authority: int = 0
    refused_not_operator: int = 0
    released_explicit: int = 0
    released_idle: int = 0
    released_resume_expired: int = 0
    resumed: int = 0


class AuthorityManager:
    """Tracks the single authority holder; every method takes time from the injected clock."""

    def __init__(self, clock: Clock, config: AuthorityConfig | None = None) -> None:
        self.clock = clock
        self.config = config or AuthorityConfig()
        self.counters = AuthorityCounters()
        self._holder: AuthorityHolder | None = None
        self.last_release: ReleaseCause | None = None

    @property
    def holder(self) -> AuthorityHolder | None:
        self.poll()
        return self._holder

    def holder_identity(self) -> str:
        holder = self.holder
        return "" if holder is None else holder.identity

    def holds(self, session: str) -> bool:
        holder = self.holder
        return holder is not None and holder.session == session

    def may_claim(self, identity: str) -> bool:
        allow = self.config.allowlist
        return allow is None or identity in allow

    def request(self, session: str, identity: str) -> AuthorityDecision:
        """Ask to pass one authority-bearing request; claims when authority is free."""
        now = self.clock.now_us()
        self.poll()
        if not self.may_claim(identity):
            self.counters.refused_not_operator += 1
            return AuthorityDecision.NOT_OPERATOR
        holder = self._holder
        if holder is None:
            self._holder = AuthorityHolder(identity, session, now, now)
            self.counters.claims += 1
            return AuthorityDecision.CLAIMED
        if holder.session == session:
            holder.last_command_us = now
            return AuthorityDecision.HELD
        self.counters.refused_not_authority += 1
        return AuthorityDecision.NOT_AUTHORITY

    def permit(self, session: str, identity: str) -> AuthorityDecision:
        """Check a request that needs authority only while somebody holds it, and never
        claims (RECOVERY_REQUEST): the holder passes (HELD), anybody else NOT_AUTHORITY, and
        while authority is free an identity that may claim passes without claiming (FREE).
        It does not refresh the holder's idle timer."""
        self.poll()
        if not self.may_claim(identity):
            self.counters.refused_not_operator += 1
            return AuthorityDecision.NOT_OPERATOR
        holder = self._holder
        if holder is None:
            return AuthorityDecision.FREE
        if holder.session == session:
            return AuthorityDecision.HELD
        self.counters.refused_not_authority += 1
        return AuthorityDecision.NOT_AUTHORITY

    def release(self, session: str) -> bool:
        """Explicit release; only the holder can, returns whether authority was released."""
        self.poll()
        if self._holder is None or self._holder.session != session:
            return False
        self._free(ReleaseCause.EXPLICIT)
        return True

    def session_opened(self, session: str, identity: str) -> bool:
        """A new authenticated session exists; True if it resumed the holder's authority.

        A resume is not a command: the idle timer keeps counting from the holder's last one."""
        self.poll()
        holder = self._holder
        if holder is None or holder.identity != identity or holder.session == session:
            return False
        holder.session = session
        holder.detached_at_us = None
        self.counters.resumed += 1
        return True

    def session_closed(self, session: str) -> None:
        """The session is gone; a holder's authority waits ``resume_window_us`` for a resume."""
        holder = self._holder
        if holder is None or holder.session != session:
            return
        holder.session = None
        holder.detached_at_us = self.clock.now_us()
        self.poll()

    def poll(self) -> ReleaseCause | None:
        """Apply the timeouts; returns why authority was freed now, if it was."""
        holder = self._holder
        if holder is None:
            return None
        now = self.clock.now_us()
        if now - holder.last_command_us >= self.config.idle_timeout_us:
            self._free(ReleaseCause.IDLE)
            return ReleaseCause.IDLE
        if (
            holder.detached_at_us is not None
            and now - holder.detached_at_us >= self.config.resume_window_us
        ):
            self._free(ReleaseCause.RESUME_EXPIRED)
            return ReleaseCause.RESUME_EXPIRED
        return None

    def next_deadline_us(self) -> int | None:
        """When :meth:`poll` will next change something (for a runner's sleep)."""
        holder = self._holder
        if holder is None:
            return None
        deadline = holder.last_command_us + self.config.idle_timeout_us
        if holder.detached_at_us is not None:
            deadline = min(deadline, holder.detached_at_us + self.config.resume_window_us)
        return deadline

    def _free(self, cause: ReleaseCause) -> None:
        self._holder = None
        self.last_release = cause
        match cause:
            case ReleaseCause.EXPLICIT:
                self.counters.released_explicit += 1
            case ReleaseCause.IDLE:
                self.counters.released_idle += 1
            case ReleaseCause.RESUME_EXPIRED:
                self.counters.released_resume_expired += 1
