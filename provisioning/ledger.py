"""The provisioning ledger: one JSON-lines record per provisioning, chained by hashes.

A production line needs to know which key went to which board, without the ledger itself
becoming a key store. So a record holds only SHA-256 fingerprints of the keys, the Wi-Fi SSID
(never the password), and what the run replaced.

**Contract** (one JSON object per line, keys sorted, no spaces)::

    {"seq": N, "time": ISO-8601 UTC, "tool_version": ..., "action": "provision"|"rotate"|
     "reprovision"|"offline", "mac": ..., "identity": ..., "keys": [{"identity", "role",
     "sha256"}], "operators": [...], "wifi_ssid": str|null, "speed_lim_mm_s": int|null,
     "encrypted": bool, "verify": "passed"|"offline", "image_sha256": ..., "replaces":
     {"keys": [{"identity", "sha256"}], "record": HASH|null}, "prev": HASH, "hash": HASH}

``hash`` is the SHA-256 of the record's canonical JSON without ``hash``; ``prev`` is the
previous record's ``hash`` (64 zeros for the first). An edited record fails its own hash; a
removed or reordered one breaks ``prev`` and ``seq``. Anyone can recompute the hashes, so the
chain shows accidents and naive edits, not a determined forger; and a cut-off tail is seen
only against a head hash noted elsewhere (``verify --head``).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

from provisioning.errors import ProvisioningError

GENESIS = "0" * 64
FILE_MODE = 0o600
PACKAGE = "esp32s3-bench-rig"


class LedgerError(ProvisioningError):
    """The ledger cannot be read or written (the board's own state is said elsewhere)."""


def tool_version() -> str:
    try:
        return f"provision-keys {metadata.version(PACKAGE)}"
    except metadata.PackageNotFoundError:
        return "provision-keys (not installed)"


def fingerprint(key: bytes) -> str:
    """The SHA-256 of a key: names it in the ledger without revealing it."""
    return hashlib.sha256(key).hexdigest()


def _canonical(doc: dict[str, Any]) -> bytes:
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def record_hash(doc: dict[str, Any]) -> str:
    return hashlib.sha256(_canonical({k: v for k, v in doc.items() if k != "hash"})).hexdigest()


@dataclass(frozen=True)
class KeyPrint:
    identity: str
    role: str
    sha256: str


@dataclass(frozen=True)
class Entry:
    """One provisioning as the ledger states it (no key, no password)."""

    action: str
    mac: str
    identity: str
    keys: tuple[KeyPrint, ...]
    operators: tuple[str, ...]
    wifi_ssid: str | None
    speed_lim_mm_s: int | None
    encrypted: bool
    verify: str
    image_sha256: str
    replaced_keys: tuple[KeyPrint, ...] = ()
    scheme: str | None = None  # the NVS encryption scheme: "flash-enc" or "hmac"

    def body(self) -> dict[str, Any]:
        out = {
            "action": self.action,
            "mac": self.mac,
            "identity": self.identity,
            "keys": [{"identity": k.identity, "role": k.role, "sha256": k.sha256}
                     for k in self.keys],
            "operators": list(self.operators),
            "wifi_ssid": self.wifi_ssid,
            "speed_lim_mm_s": self.speed_lim_mm_s,
            "encrypted": self.encrypted,
            "verify": self.verify,
            "image_sha256": self.image_sha256,
        }
        if self.encrypted:
            out["scheme"] = self.scheme or "flash-enc"
        return out


@dataclass(frozen=True)
class Problem:
    line: int
    message: str

    def __str__(self) -> str:
        return f"line {self.line}: {self.message}"


@dataclass(frozen=True)
class Verdict:
    records: int
    head: str
    problems: tuple[Problem, ...]

    @property
    def ok(self) -> bool:
        return not self.problems


# One writer per ledger file in this process (batch threads), flock across processes.
_LOCKS: dict[str, threading.Lock] = {}
_LOCKS_GUARD = threading.Lock()


def _lock_for(path: Path) -> threading.Lock:
    key = str(path.resolve())
    with _LOCKS_GUARD:
        return _LOCKS.setdefault(key, threading.Lock())


def _parse_lines(data: bytes) -> Iterator[tuple[int, dict[str, Any] | None, str]]:
    """(line number, record or None, error) for each non-empty line."""
    for n, raw in enumerate(data.split(b"\n"), start=1):
        if not raw.strip():
            continue
        try:
            doc = json.loads(raw)
        except (ValueError, UnicodeDecodeError):
            yield n, None, "not a JSON record"
            continue
        if not isinstance(doc, dict):
            yield n, None, "not a JSON object"
            continue
        yield n, doc, ""


def read_records(path: Path) -> list[dict[str, Any]]:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise LedgerError(f"{path}: no such ledger") from None
    except OSError as exc:
        raise LedgerError(f"cannot read the ledger {path}: {exc.strerror or exc}") from None
    out: list[dict[str, Any]] = []
    for n, doc, err in _parse_lines(data):
        if doc is None:
            raise LedgerError(f"{path} line {n}: {err}; run `provision-keys ledger verify`")
        out.append(doc)
    return out


def append(path: Path, entry: Entry, now: datetime | None = None) -> dict[str, Any]:
    """Append ``entry`` as the next record (fsynced) and return it.

    The last record is read under the same lock that guards the write, so concurrent
    appends (the batch's threads, or two runs on one ledger) chain one after another.
    """
    when = (now or datetime.now(UTC)).astimezone(UTC)
    with _lock_for(path):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_APPEND, FILE_MODE)
        except OSError as exc:
            raise LedgerError(f"cannot open the ledger {path}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            size = os.fstat(fd).st_size
            existing = os.pread(fd, size, 0) if size else b""
            last: dict[str, Any] | None = None
            count = 0
            previous_for_mac: str | None = None
            for _, doc, _err in _parse_lines(existing):
                if doc is None:
                    raise LedgerError(
                        f"{path} has a damaged record: run `provision-keys ledger verify "
                        f"{path}`; nothing was appended"
                    )
                last, count = doc, count + 1
                if doc.get("mac") == entry.mac:
                    previous_for_mac = str(doc.get("hash"))
            doc = {
                "seq": count + 1,
                "time": when.strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
                "tool_version": tool_version(),
                **entry.body(),
                "replaces": {
                    "keys": [{"identity": k.identity, "sha256": k.sha256}
                             for k in entry.replaced_keys],
                    "record": previous_for_mac,
                },
                "prev": str(last["hash"]) if last is not None else GENESIS,
            }
            doc["hash"] = record_hash(doc)
            line = _canonical(doc) + b"\n"
            if existing and not existing.endswith(b"\n"):
                line = b"\n" + line
            os.write(fd, line)
            os.fsync(fd)
        except OSError as exc:
            why = exc.strerror or exc
            raise LedgerError(f"cannot append to the ledger {path}: {why}") from None
        finally:
            with contextlib.suppress(OSError):
                os.close(fd)
    return doc


def verify(path: Path, head: str | None = None) -> Verdict:
    """Every record's own hash, its link to the one before, and the sequence numbers."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LedgerError(f"cannot read the ledger {path}: {exc.strerror or exc}") from None
    problems: list[Problem] = []
    prev = GENESIS
    count = 0
    for n, doc, err in _parse_lines(data):
        count += 1
        if doc is None:
            problems.append(Problem(n, f"{err} (edited or cut)"))
            prev = "?"
            continue
        own = doc.get("hash")
        if own != record_hash(doc):
            problems.append(Problem(n, "edited: the record does not match its own hash"))
        if doc.get("prev") != prev:
            problems.append(Problem(
                n, "a record before this one was removed, edited or moved (prev hash differs)"
            ))
        if doc.get("seq") != count:
            problems.append(Problem(
                n, f"sequence number {doc.get('seq')!r} where {count} was due (removed or "
                "reordered records)"
            ))
        prev = str(own)
    if head is not None and prev != head:
        problems.append(Problem(
            count, "the last record is not the given --head: records were cut off or added"
        ))
    return Verdict(count, prev, tuple(problems))


def table_rows(records: Sequence[dict[str, Any]]) -> list[tuple[str, ...]]:
    """seq, time, action, MAC, identity, key fingerprint (short), encrypted, verify, replaces."""
    rows: list[tuple[str, ...]] = []
    for doc in records:
        keys = doc.get("keys") or []
        robot = next((k for k in keys if isinstance(k, dict) and k.get("role") == "robot"), {})
        replaced = (doc.get("replaces") or {}).get("keys") or []
        rows.append((
            str(doc.get("seq", "?")),
            str(doc.get("time", "?")),
            str(doc.get("action", "?")),
            str(doc.get("mac", "?")),
            str(doc.get("identity", "?")),
            str(robot.get("sha256", "?"))[:16],
            "yes" if doc.get("encrypted") else "no",
            str(doc.get("verify", "?")),
            ", ".join(str(k.get("sha256", "?"))[:16] for k in replaced if isinstance(k, dict))
            or "-",
        ))
    return rows
