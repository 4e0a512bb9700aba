"""The rig's DTLS 1.2 PSK control client (python-mbedtls) and the provisioning credentials file.

A synchronous link driver: load the credentials ``provision-keys`` wrote, pick an identity,
handshake with the robot (or its emulator), send control requests and wait for their replies,
collect telemetry arriving in between. It knows the wire format and nothing of the firmware.
Keys never appear in a repr, a log line or an error message.
"""

from __future__ import annotations

import json
import select
import socket
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

from mbedtls import tls
from mbedtls.exceptions import TLSError

from firmware_ref.net.dtls_server import DTLS_CIPHERS, DTLS_PORT
from rig.errors import UserError
from rig.links import control_codec as cp

ROLES = ("robot", "operator")
MIN_KEY_BYTES = 16
TELEMETRY_BACKLOG = 256
KEEPALIVE_S = 20.0  # well inside the server's 60 s session idle timeout


class CredentialsError(UserError):
    """The credentials file is missing, unreadable or not in the provision-keys format."""


class DtlsLinkError(UserError):
    """The DTLS link to the robot failed (handshake refused, timed out, or closed)."""


class DtlsTimeout(DtlsLinkError):
    """No answer from the robot within the timeout."""


@dataclass(frozen=True)
class Credential:
    identity: str
    key: bytes = field(repr=False)
    role: str = "operator"


@dataclass(frozen=True)
class Credentials:
    identities: tuple[Credential, ...]
    host: str | None = None
    dtls_port: int | None = None

    def choose(self, identity: str | None = None, role: str | None = None) -> Credential:
        """The named identity, else the first of ``role``, else the first operator, else the
        robot's own identity."""
        if identity is not None:
            for cred in self.identities:
                if cred.identity == identity:
                    return cred
            known = ", ".join(c.identity for c in self.identities)
            raise CredentialsError(
                f"identity {identity!r} is not in the credentials file (it has: {known})"
            )
        wanted = (role,) if role is not None else ("operator", "robot")
        for r in wanted:
            for cred in self.identities:
                if cred.role == r:
                    return cred
        raise CredentialsError(
            f"the credentials file has no identity with role {role!r}; "
            f"re-run provision-keys with --credentials-out"
        )


def parse_credentials(text: str, origin: str = "credentials") -> Credentials:
    """Parse the provision-keys credentials JSON (see docs/provisioning.md)."""
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CredentialsError(
            f"{origin} is not JSON (line {exc.lineno}); "
            f"use the file provision-keys --credentials-out wrote"
        ) from None
    if not isinstance(raw, dict) or not isinstance(raw.get("identities"), list):
        raise CredentialsError(f"{origin} has no 'identities' list; it is not a credentials file")
    creds: list[Credential] = []
    for n, entry in enumerate(raw["identities"]):
        where = f"{origin}: identities[{n}]"
        if not isinstance(entry, dict):
            raise CredentialsError(f"{where} is not an object")
        identity, key_hex, role = entry.get("identity"), entry.get("key"), entry.get("role")
        if not isinstance(identity, str) or not identity:
            raise CredentialsError(f"{where} has no identity string")
        if role not in ROLES:
            raise CredentialsError(
                f"{where} ({identity}) has role {role!r}; expected one of {', '.join(ROLES)}"
            )
        if not isinstance(key_hex, str):
            raise CredentialsError(f"{where} ({identity}) has no key hex string")
        try:
            key = bytes.fromhex(key_hex)
        except ValueError:
            raise CredentialsError(f"{where} ({identity}) key is not hex") from None
        if len(key) < MIN_KEY_BYTES:
            raise CredentialsError(
                f"{where} ({identity}) key is {len(key)} bytes, at least {MIN_KEY_BYTES} "
                f"required; re-provision"
            )
        creds.append(Credential(identity, key, role))
    if not creds:
        raise CredentialsError(f"{origin} lists no identities; re-run provision-keys")
    host = raw.get("host")
    port = raw.get("dtls_port")
    if host is not None and not isinstance(host, str):
        raise CredentialsError(f"{origin}: host must be a string")
    if port is not None and (not isinstance(port, int) or not 0 < port < 65536):
        raise CredentialsError(f"{origin}: dtls_port must be a port number")
    return Credentials(tuple(creds), host, port)


def load_credentials(path: str | Path) -> Credentials:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise CredentialsError(f"cannot read credentials file {p}: {exc.strerror or exc}") from None
    return parse_credentials(text, str(p))


@dataclass
class ClientCounters:
    sent: int = 0
    replies: int = 0
    telemetry: int = 0
    undecodable: int = 0
    stale_replies: int = 0


class DtlsControlClient:
    """One DTLS session with the robot's control server; not thread-safe (one user at a time)."""

    def __init__(
        self,
        host: str,
        port: int,
        credential: Credential,
        *,
        ciphers: tuple[str, ...] = DTLS_CIPHERS,
        timeout_s: float = 5.0,
    ) -> None:
        self.host = host
        self.port = port
        self.identity = credential.identity
        self.timeout_s = timeout_s
        # the configuration holds the key and its repr shows it: keep it a local only
        conf = tls.DTLSConfiguration(
            ciphers=ciphers,
            pre_shared_key=(credential.identity, credential.key),
            validate_certificates=False,
            lowest_supported_version=tls.DTLSVersion.DTLSv1_2,
            highest_supported_version=tls.DTLSVersion.DTLSv1_2,
        )
        self._buffer = tls.ClientContext(conf).wrap_buffers(None)
        del conf
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.connect((host, port))
        self._seq = 0
        self.telemetry: deque[cp.Telemetry] = deque(maxlen=TELEMETRY_BACKLOG)
        self.counters = ClientCounters()
        self.handshake_s: float | None = None
        self.connected = False
        self._last_send = 0.0

    def __repr__(self) -> str:
        return f"<DtlsControlClient {self.identity}@{self.host}:{self.port}>"

    @classmethod
    def from_credentials(
        cls,
        credentials: Credentials,
        *,
        identity: str | None = None,
        role: str | None = None,
        host: str | None = None,
        port: int | None = None,
        ciphers: tuple[str, ...] = DTLS_CIPHERS,
        timeout_s: float = 5.0,
    ) -> DtlsControlClient:
        """A client for the chosen identity; host/port default to the file's, then loopback."""
        return cls(
            host or credentials.host or "127.0.0.1",
            port or credentials.dtls_port or DTLS_PORT,
            credentials.choose(identity, role),
            ciphers=ciphers,
            timeout_s=timeout_s,
        )

    @property
    def local_address(self) -> tuple[str, int]:
        addr = self._sock.getsockname()
        return addr[0], addr[1]

    @property
    def cipher(self) -> str:
        return str(self._buffer.cipher()) if self.connected else ""

    # -- handshake --------------------------------------------------------------------

    def connect(self) -> float:
        """Run the DTLS handshake; returns its duration in seconds."""
        start = time.perf_counter()
        deadline = start + self.timeout_s
        while True:
            try:
                done = self._handshake_step()
            except TLSError as exc:
                raise DtlsLinkError(
                    f"DTLS handshake with {self.host}:{self.port} as {self.identity} failed "
                    f"({_tls_reason(exc)}); check the identity, key and cipher"
                ) from None
            if done:
                break
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                raise DtlsTimeout(
                    f"DTLS handshake with {self.host}:{self.port} timed out after "
                    f"{self.timeout_s:g} s; is the robot (or emulator) up and provisioned?"
                )
            # short waits: Mbed TLS retransmits the last flight on its own timer when polled
            data = self._recv(min(remaining, 0.1))
            if data is not None:
                self._buffer.receive_from_network(data)
        self.handshake_s = time.perf_counter() - start
        self.connected = True
        return self.handshake_s

    def _handshake_step(self) -> bool:
        while True:
            state: object = self._buffer._handshake_state
            if state is tls.HandshakeStep.HANDSHAKE_OVER:
                self._flush()
                return True
            try:
                self._buffer.do_handshake()
            except tls.WantWriteError:
                self._flush()
            except tls.WantReadError:
                self._flush()
                return False

    def _flush(self) -> None:
        pending = self._buffer.peek_outgoing(65536)
        if pending:
            self._buffer.consume_outgoing(len(pending))
            try:
                self._sock.send(pending)
            except OSError as exc:
                raise DtlsLinkError(
                    f"cannot send to {self.host}:{self.port}: {exc.strerror or exc}"
                ) from None

    def _recv(self, timeout_s: float) -> bytes | None:
        ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
        if not ready:
            return None
        try:
            return self._sock.recv(65536)
        except ConnectionRefusedError:
            raise DtlsLinkError(
                f"nothing listens on {self.host}:{self.port} (ICMP port unreachable); "
                f"check the DTLS port"
            ) from None

    # -- application data ---------------------------------------------------------------

    def next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def send_raw(self, payload: bytes) -> None:
        """Send one application record as-is (tests use it for malformed requests)."""
        if not self.connected:
            raise DtlsLinkError("not connected: call connect() first")
        self._buffer.write(payload)
        self._flush()
        self.counters.sent += 1
        self._last_send = time.perf_counter()

    def request(self, message: cp.Request, timeout_s: float | None = None) -> cp.Reply:
        """Send ``message`` and wait for its reply; telemetry arriving meanwhile is kept."""
        self.send_raw(cp.encode(message))
        return self.wait_reply(message.seq, timeout_s)

    def wait_reply(self, seq: int, timeout_s: float | None = None) -> cp.Reply:
        deadline = time.perf_counter() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            for message in self._receive_until(deadline):
                if isinstance(message, cp.Reply):
                    if message.seq == seq:
                        self.counters.replies += 1
                        return message
                    self.counters.stale_replies += 1
            if time.perf_counter() >= deadline:
                raise DtlsTimeout(
                    f"no reply to request {seq} from {self.host}:{self.port} within "
                    f"{self.timeout_s if timeout_s is None else timeout_s:g} s"
                )

    def _receive_until(self, deadline: float) -> list[cp.Reply | cp.Telemetry]:
        data = self._recv(deadline - time.perf_counter())
        if data is None:
            return []
        try:
            self._buffer.receive_from_network(data)
        except TLSError:
            return []
        out: list[cp.Reply | cp.Telemetry] = []
        while True:
            try:
                payload = self._buffer.read(65536)
            except (tls.WantReadError, tls.WantWriteError):
                break
            except TLSError as exc:
                self.connected = False
                raise DtlsLinkError(
                    f"the robot closed the DTLS session ({_tls_reason(exc)}); reconnect"
                ) from None
            if not payload:
                break
            try:
                message = cp.decode(payload)
            except cp.ControlProtocolError:
                self.counters.undecodable += 1
                continue
            if isinstance(message, cp.Telemetry):
                self.counters.telemetry += 1
                self.telemetry.append(message)
            elif isinstance(message, cp.Reply):
                out.append(message)
            else:
                self.counters.undecodable += 1
        self._flush()
        return out

    def receive_telemetry(self, timeout_s: float | None = None) -> cp.Telemetry:
        """The oldest telemetry not yet taken, waiting for one if none is queued."""
        deadline = time.perf_counter() + (self.timeout_s if timeout_s is None else timeout_s)
        while not self.telemetry:
            self._receive_until(deadline)
            if not self.telemetry and time.perf_counter() >= deadline:
                raise DtlsTimeout(f"no telemetry from {self.host}:{self.port} in time")
        return self.telemetry.popleft()

    def pump(self, duration_s: float, keepalive_s: float = KEEPALIVE_S) -> None:
        """Receive (telemetry) for ``duration_s``; sends a PING whenever nothing was sent for
        ``keepalive_s``, since the robot drops sessions that stay silent (60 s)."""
        deadline = time.perf_counter() + duration_s
        while (now := time.perf_counter()) < deadline:
            if now - self._last_send >= keepalive_s:
                self.send_raw(cp.encode(cp.Ping(self.next_seq())))
            self._receive_until(min(deadline, self._last_send + keepalive_s))

    # -- requests by name -----------------------------------------------------------------

    def velocity(self, vx_mps: float, vy_mps: float = 0.0, wz_radps: float = 0.0) -> cp.Reply:
        return self.request(cp.Velocity(self.next_seq(), vx_mps, vy_mps, wz_radps))

    def release(self) -> cp.Reply:
        return self.request(cp.Release(self.next_seq()))

    def soft_stop(self) -> cp.Reply:
        return self.request(cp.SoftStop(self.next_seq()))

    def request_recovery(self) -> cp.Reply:
        """``safety_reset()``: the first recovery step after a software stop."""
        return self.request(cp.RecoveryRequest(self.next_seq()))

    def confirm_recovery(self) -> cp.Reply:
        return self.request(cp.RecoveryConfirm(self.next_seq()))

    def set_speed_limit(self, speed_limit_mps: float) -> cp.Reply:
        return self.request(cp.SetSpeedLimit(self.next_seq(), speed_limit_mps))

    def ping(self, token: int = 0) -> cp.Reply:
        return self.request(cp.Ping(self.next_seq(), token))

    # -- teardown ---------------------------------------------------------------------------

    def close(self) -> None:
        """Send close_notify (best effort) and close the socket."""
        if self.connected:
            try:
                self._buffer.shutdown()
                self._flush()
            except (TLSError, DtlsLinkError):
                pass
            self.connected = False
        self._sock.close()

    def __enter__(self) -> DtlsControlClient:
        if not self.connected:
            self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _tls_reason(exc: TLSError) -> str:
    """Mbed TLS's error text (never key material), or a generic phrase."""
    text = str(exc).strip()
    return text or type(exc).__name__
