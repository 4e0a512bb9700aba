"""Network benchmark figures: DTLS handshake time (rig client vs openssl s_client), request
round-trip latency over DTLS and plaintext, and how many sessions the robot holds at once.

Runs against any robot or emulator address through the rig's own link drivers and the system
openssl; it knows nothing of the firmware internals.
"""

from __future__ import annotations

import shutil
import statistics
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from rig.links import control_codec as cp
from rig.links.dtls_client import Credential, DtlsControlClient, DtlsLinkError
from rig.links.plaintext import PlaintextLink

OPENSSL_CIPHERS = {
    "TLS-PSK-WITH-AES-128-GCM-SHA256": "PSK-AES128-GCM-SHA256",
    "TLS-PSK-WITH-AES-256-GCM-SHA384": "PSK-AES256-GCM-SHA384",
}


class NetBenchError(Exception):
    """A benchmark step could not run (openssl missing, robot unreachable)."""


@dataclass(frozen=True)
class Latency:
    samples: int
    p50_ms: float
    p99_ms: float
    max_ms: float

    @classmethod
    def of(cls, seconds: list[float]) -> Latency:
        if not seconds:
            raise NetBenchError("no latency samples were collected")
        ms = sorted(s * 1000.0 for s in seconds)
        p99 = ms[min(len(ms) - 1, round(0.99 * (len(ms) - 1)))]
        return cls(len(ms), statistics.median(ms), p99, ms[-1])

    def describe(self) -> str:
        return f"p50 {self.p50_ms:.3f} ms, p99 {self.p99_ms:.3f} ms, max {self.max_ms:.3f} ms"


def rig_handshake_s(
    host: str, port: int, credential: Credential, cipher: str, runs: int = 5
) -> float:
    """Median time of a full DTLS handshake (cookie round trip included) by the rig client."""
    times: list[float] = []
    for _ in range(runs):
        client = DtlsControlClient(host, port, credential, ciphers=(cipher,), timeout_s=5.0)
        try:
            times.append(client.connect())
        finally:
            client.close()
    return statistics.median(times)


@contextmanager
def openssl_session(host: str, port: int, credential: Credential, cipher: str) -> Iterator[float]:
    """Run ``openssl s_client`` until it reports CONNECTION ESTABLISHED and yield the wall
    time that took (process start-up included); the session stays open inside the block.

    s_client only takes the key on its command line, where local ``ps`` can see it: use
    this with bench keys, never with a fleet robot's."""
    openssl = shutil.which("openssl")
    if openssl is None:
        raise NetBenchError("openssl is not installed; install it to compare handshakes")
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [
            openssl, "s_client", "-dtls1_2", "-brief",
            "-connect", f"{host}:{port}",
            "-psk", credential.key.hex(), "-psk_identity", credential.identity,
            "-cipher", OPENSSL_CIPHERS[cipher],
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )  # fmt: skip
    assert proc.stdout is not None and proc.stdin is not None
    try:
        # Bytes, not text: s_client also echoes what the peer sends, and a binary datagram
        # there is not UTF-8. Only the line searched for is decoded.
        established = any(
            "CONNECTION ESTABLISHED" in line.decode("utf-8", errors="replace")
            for line in proc.stdout
        )
        if not established:
            raise NetBenchError(f"openssl s_client could not handshake with {host}:{port}")
        yield time.perf_counter() - t0
    finally:
        proc.stdin.close()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def openssl_handshake_s(
    host: str, port: int, credential: Credential, cipher: str, runs: int = 3
) -> float:
    """Median client-side time for ``openssl s_client`` to report CONNECTION ESTABLISHED,
    minus the median start-up time of the openssl binary itself (``openssl version``)."""
    openssl = shutil.which("openssl")
    if openssl is None:
        raise NetBenchError("openssl is not installed; install it to compare handshakes")
    startup: list[float] = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run([openssl, "version"], capture_output=True, check=False)
        startup.append(time.perf_counter() - t0)
    times: list[float] = []
    for _ in range(runs):
        with openssl_session(host, port, credential, cipher) as elapsed:
            times.append(elapsed)
    return max(0.0, statistics.median(times) - statistics.median(startup))


def dtls_request_latency(client: DtlsControlClient, samples: int = 200) -> Latency:
    """Round trip of a VELOCITY request to its reply (the reply leaves after the firmware's
    cmd_vel call returned, so this bounds command-to-firmware latency from above)."""
    times: list[float] = []
    for _ in range(samples):
        t0 = time.perf_counter()
        client.velocity(0.0)
        times.append(time.perf_counter() - t0)
    return Latency.of(times)


def plaintext_request_latency(host: str, port: int, samples: int = 200) -> Latency:
    """The same round trip on the plaintext port (needs CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL)."""
    times: list[float] = []
    with PlaintextLink(host, port, timeout_s=1.0) as link:
        for seq in range(1, samples + 1):
            t0 = time.perf_counter()
            if link.request_or_none(cp.Velocity(seq, 0.0, 0.0, 0.0)) is None:
                raise NetBenchError(
                    f"no plaintext reply from {host}:{port}; is "
                    f"CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL enabled?"
                )
            times.append(time.perf_counter() - t0)
    return Latency.of(times)


def sessions_held(
    host: str, port: int, credential: Credential, attempts: int = 8, timeout_s: float = 1.0
) -> int:
    """Open sessions one after another until the robot refuses one; returns how many it held
    at once (all of them answer a ping at the end)."""
    clients: list[DtlsControlClient] = []
    try:
        for _ in range(attempts):
            client = DtlsControlClient(host, port, credential, timeout_s=timeout_s)
            try:
                client.connect()
            except DtlsLinkError:
                client.close()
                break
            clients.append(client)
        return sum(1 for c in clients if c.ping().result is cp.ResultCode.ACCEPTED)
    finally:
        for c in clients:
            c.close()
