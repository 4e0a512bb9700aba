"""``provision-keys batch``: many boards at once, one thread and one esptool connection each.

Each board runs the same :func:`provisioning.flow.provision_board` as a single run; this
module adds what a production line needs around it: ports from globs, one credentials file per
board in a private folder, one ledger record per board, keys unique across the batch, and a
row per board that says what happened and what to do. One board's failure never stops the
others. A re-run of the same batch skips the boards whose credentials file already matches
what they hold, so it finishes only what failed. Knows nothing of the terminal (the CLI
prints the rows).
"""

from __future__ import annotations

import glob
import secrets
import stat
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import AbstractContextManager
from dataclasses import dataclass, replace
from pathlib import Path

from provisioning import ledger
from provisioning.credentials import load_credentials
from provisioning.errors import (
    BoardError,
    BoardState,
    CredentialsFileError,
    ProvisioningError,
    ValidationError,
)
from provisioning.flasher import Board
from provisioning.flow import (
    AlreadyProvisioned,
    ProvisionRequest,
    Reporter,
    ledger_entry,
    provision_board,
)
from provisioning.identity import robot_identity
from provisioning.resume import InterruptedRunFound

_GLOB_CHARS = set("*?[")


def expand_ports(patterns: Sequence[str]) -> list[str]:
    """Ports in the order given; a glob (``/dev/ttyUSB*``) expands sorted; duplicates once."""
    out: list[str] = []
    for pattern in patterns:
        if "://" not in pattern and _GLOB_CHARS & set(pattern):
            found = sorted(glob.glob(pattern))
            if not found:
                raise ValidationError(f"--port {pattern} matches no device")
            out.extend(found)
        else:
            out.append(pattern)
    unique = list(dict.fromkeys(out))
    if not unique:
        raise ValidationError("give at least one --port")
    return unique


def credentials_dir(path: Path) -> Path:
    """The folder for one credentials file per board: made 0700, refused if others can read."""
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        mode = path.stat().st_mode
    except OSError as exc:
        raise ValidationError(f"cannot create --credentials-dir {path}: {exc.strerror}") from None
    if not stat.S_ISDIR(mode):
        raise ValidationError(f"--credentials-dir {path} is not a folder")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValidationError(
            f"--credentials-dir {path} is open to other users (mode {stat.S_IMODE(mode):04o}): "
            f"chmod 700 it"
        )
    return path


class UniqueKeys:
    """The batch's one random source: a key already handed out in this batch is never given
    again (a repeat from the CSPRNG would be a broken RNG; it is drawn again, and counted)."""

    def __init__(self, source: Callable[[int], bytes] = secrets.token_bytes) -> None:
        self._source = source
        self._seen: set[bytes] = set()
        self._lock = threading.Lock()
        self.repeats = 0

    def __call__(self, n: int) -> bytes:
        with self._lock:
            for _ in range(100):
                key = self._source(n)
                if key not in self._seen:
                    self._seen.add(key)
                    return key
                self.repeats += 1
        raise ProvisioningError("the random source keeps repeating keys: refusing to go on")


@dataclass(frozen=True)
class Row:
    """One board's outcome: ``ok`` is false for a failure, whose ``advice`` says what to do."""

    port: str
    mac: str
    identity: str
    result: str
    ok: bool
    advice: str = ""
    seconds: float = 0.0


BoardFactory = Callable[[str], AbstractContextManager[Board]]
ReporterFactory = Callable[[str], Reporter]


@dataclass(frozen=True)
class BatchRequest:
    ports: tuple[str, ...]
    template: ProvisionRequest
    credentials_dir: Path
    ledger: Path
    reprovision: bool = False  # fresh keys even on boards that already verify


def _already_done(folder: Path, error: AlreadyProvisioned) -> bool:
    """The board's keys are exactly those in its credentials file from an earlier run."""
    path = folder / f"{error.identity}.json"
    try:
        held = load_credentials(path).psk_store()
    except (CredentialsFileError, OSError):
        return False
    return held == {e.identity: e.key for e in error.keys}


def provision_one(
    port: str,
    batch: BatchRequest,
    open_board: BoardFactory,
    reporter: Reporter,
    keys: UniqueKeys,
    clock: Callable[[], float],
) -> Row:
    """One board, start to end; every failure becomes its row, never an exception."""
    t0 = clock()
    mac, identity = "?", "?"

    def row(result: str, ok: bool, advice: str = "") -> Row:
        return Row(port, mac, identity, result, ok, advice, clock() - t0)

    rerun = "re-run the batch for this port"
    try:
        with open_board(port) as board:
            mac = str(board.mac)
            identity = robot_identity(board.mac)
            target = batch.credentials_dir / f"{identity}.json"
            fresh = not (batch.template.rotate or batch.reprovision)
            # force is safe: a board that verifies is refused before anything is written
            # (fresh_only), so an existing file is replaced only for a board that does not
            # hold its keys (blank, or cut off mid-write)
            request = replace(batch.template, credentials_out=target, force=True,
                              fresh_only=fresh)
            try:
                result = provision_board(board, request, reporter, keys)
            except AlreadyProvisioned as exc:
                if _already_done(batch.credentials_dir, exc):
                    return row("already done", True, f"credentials in {target} match the board")
                return row(
                    "refused: already provisioned", False,
                    "its keys are not the ones in --credentials-dir: add --rotate for a new "
                    "robot key or --reprovision for all new keys",
                )  # fmt: skip
            doc = ledger.append(batch.ledger, ledger_entry(result, request))
            what = "rotated" if result.rotated else "provisioned"
            return row(f"{what}, verified", True, f"ledger record {doc['seq']}")
    except InterruptedRunFound as exc:
        return row("refused: interrupted run found", False,
                   f"{exc}; finish it with provision-keys --port {port} --credentials-out "
                   f"{exc.leftover.target} --resume")  # fmt: skip
    except BoardError as exc:
        if exc.state is BoardState.PARTIAL:
            # the message already says: re-run the same command (this batch) for it
            return row("FAILED mid-write", False, str(exc))
        return row("FAILED", False, f"{exc}; then {rerun}")
    except ledger.LedgerError as exc:
        return row("provisioned, NOT in the ledger", False, f"{exc}; add its record by hand")
    except ProvisioningError as exc:
        return row("FAILED", False, str(exc))


def run_batch(
    batch: BatchRequest,
    open_board: BoardFactory,
    reporter_for: ReporterFactory,
    keys: UniqueKeys | None = None,
    clock: Callable[[], float] | None = None,
) -> list[Row]:
    """Every port in parallel (a thread each); rows in the order of ``batch.ports``."""
    batch.template.check()
    credentials_dir(batch.credentials_dir)
    source = keys or UniqueKeys()
    tick = clock or time.perf_counter
    with ThreadPoolExecutor(max_workers=max(1, len(batch.ports)),
                            thread_name_prefix="provision") as pool:
        futures = [
            pool.submit(provision_one, port, batch, open_board, reporter_for(port), source, tick)
            for port in batch.ports
        ]
        return [f.result() for f in futures]


def describe_failures(rows: Sequence[Row]) -> str:
    bad = [r for r in rows if not r.ok]
    return f"{len(rows) - len(bad)} of {len(rows)} boards done" + (
        f"; {len(bad)} failed: " + ", ".join(r.port for r in bad) if bad else ""
    )

