"""The provisioning run: validate, read the board, build and check the image, flash, verify.

The strategy behind ``provision-keys`` (the CLI is a thin shell over :func:`provision_board`
and :func:`dry_run`). It talks to a board only through :class:`provisioning.flasher.Board`,
so tests drive it with an in-memory board; it prints nothing itself (a :class:`Reporter`
does), and no key or password ever reaches a message.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

from firmware_ref.nvs.commit import COMMIT_KEY, commit_value
from firmware_ref.nvs.encrypted import NvsSecurityKeys, decrypt_partition
from firmware_ref.partitions import (
    DEFAULT_NVS_SIZE,
    PARTITION_TABLE_MAX_LEN,
    PARTITION_TABLE_OFFSET,
    Partition,
    PartitionError,
    PartitionTable,
)
from firmware_ref.settings import PskIdentity
from provisioning.credentials import CredentialEntry, Credentials, StagedCredentials, check_target
from provisioning.encryption import (
    KEY_BYTES,
    generate_nvs_keys,
    hmac_key_path_for,
    hmac_nvs_keys,
    keys_partition_of,
    keys_path_for,
    plain_layout,
    previous_keys_path,
    read_hmac_key,
    read_keys_file,
    read_with_keys,
    table_path_for,
    table_with_keys_partition,
    write_keys_file,
)
from provisioning.errors import (
    BoardError,
    BoardState,
    ImageBuildError,
    ProvisioningError,
    ValidationError,
)
from provisioning.flasher import BOARD_ERRORS, Board, KeyBlockState, ProgressFn, md5_hex
from provisioning.identity import MacAddress, robot_identity
from provisioning.image import (
    NS_OPERATORS,
    NS_SAFETY,
    NS_SECURITY,
    PAGE_SIZE,
    Layout,
    NvsValue,
    ProvisioningPlan,
    build_image,
    check_partition_size,
    read_layout,
    with_commit,
)
from provisioning.keys import DEFAULT_KEY_BYTES, RandomSource, check_key_bytes, generate_psk
from provisioning.ledger import Entry, KeyPrint, fingerprint
from provisioning.resume import (
    InterruptedRunFound,
    Leftover,
    board_holds,
    find_leftovers,
    install,
    remove_stale,
)
from provisioning.secret_file import write_secret
from provisioning.validate import validate_operators
from provisioning.write_order import write_plan

DTLS_PORT = 5684
WRITE_ATTEMPTS = 2  # one retry of write + verify on the same link before giving up


@dataclass(frozen=True)
class ProvisionRequest:
    """What the user asked for, already validated by :mod:`provisioning.validate`."""

    operator_names: tuple[str, ...] = ()
    speed_lim_mm_s: int | None = None
    wifi_ssid: str | None = None
    wifi_password: str | None = field(default=None, repr=False)
    rotate: bool = False
    key_bytes: int = DEFAULT_KEY_BYTES
    credentials_out: Path | None = None
    force: bool = False
    host: str | None = None
    dtls_port: int | None = DTLS_PORT
    resume: bool = False  # finish an interrupted run (provisioning/resume.py); no flash write
    # refuse a board whose store already verifies (the batch's "already provisioned")
    fresh_only: bool = False
    # encrypted NVS (flash-encryption scheme): entries XTS-encrypted, keys in nvs_keys
    encrypt: bool = False
    # the host copy of the NVS keys (default: NAME-nvs-keys.bin beside credentials_out)
    nvs_keys_file: Path | None = None
    # "flash-enc" (keys in nvs_keys) or "hmac" (keys derived from an eFuse HMAC_UP key)
    scheme: str = "flash-enc"
    # --scheme hmac: the HMAC key to burn (or the board's, already burned); default: a fresh
    # one, kept in NAME-hmac-key.bin beside credentials_out
    hmac_key_file: Path | None = None
    # --scheme hmac: the eFuse key block (0..5) the firmware's CONFIG_NVS_SEC_HMAC_EFUSE_KEY_ID
    # names; default the board's HMAC_UP block, else its first unused one
    hmac_key_block: int | None = None
    # "md5": the loader hashes the written partition on the board (no bytes come back);
    # "readback": also read the whole partition back and compare it byte for byte
    verify: str = "md5"

    def check(self) -> None:
        check_key_bytes(self.key_bytes)
        validate_operators(self.operator_names)
        if self.resume and (
            self.rotate or self.operator_names or self.speed_lim_mm_s is not None or self.wifi_ssid
        ):
            raise ValidationError(
                "--resume finishes an interrupted run as it was: drop the other options"
            )
        if (self.wifi_ssid is None) != (self.wifi_password is None):
            raise ValidationError("give both --wifi-ssid and a Wi-Fi password, or neither")
        others = (self.operator_names, self.speed_lim_mm_s, self.wifi_ssid)
        check_rotate_alone(self.rotate, any(o not in ((), None) for o in others))
        if self.credentials_out is not None:
            check_target(self.credentials_out, self.force)
        if self.scheme not in ("flash-enc", "hmac"):
            raise ValidationError(f"--scheme {self.scheme}: use flash-enc or hmac")
        if (self.scheme == "hmac" or self.hmac_key_file is not None) and not self.encrypt:
            raise ValidationError("--scheme hmac and --hmac-key-file belong to --encrypt")
        if self.hmac_key_block is not None and not (
            self.scheme == "hmac" and 0 <= self.hmac_key_block <= 5
        ):
            raise ValidationError("--hmac-key-block is 0..5 and belongs to --scheme hmac")
        if self.hmac_key_file is not None and self.scheme != "hmac":
            raise ValidationError("--hmac-key-file belongs to --scheme hmac")
        if self.scheme == "hmac" and self.nvs_keys_file is not None:
            raise ValidationError(
                "--nvs-keys is the flash-encryption scheme's keys file; with --scheme hmac "
                "the key material is the eFuse key (--hmac-key-file)"
            )

    @property
    def hmac_key_path(self) -> Path | None:
        """Where the host copy of the board's eFuse HMAC key is (or goes)."""
        if self.hmac_key_file is not None:
            return self.hmac_key_file
        return None if self.credentials_out is None else hmac_key_path_for(self.credentials_out)

    @property
    def keys_file(self) -> Path | None:
        if self.nvs_keys_file is not None:
            return self.nvs_keys_file
        return None if self.credentials_out is None else keys_path_for(self.credentials_out)


def check_rotate_alone(rotate: bool, other_settings: bool) -> None:
    if rotate and other_settings:
        raise ValidationError(
            "--rotate changes only the robot key and keeps everything else: drop the "
            "Wi-Fi, operator and speed-limit options (or provision without --rotate)"
        )


class Reporter(Protocol):
    def step(self, message: str) -> None: ...

    def progress(self, phase: str, done: int, total: int) -> None: ...


class SilentReporter:
    def step(self, message: str) -> None:
        pass

    def progress(self, phase: str, done: int, total: int) -> None:
        pass


@dataclass(frozen=True)
class ProvisionResult:
    mac: MacAddress
    identity: str
    partition: Partition
    image: bytes = field(repr=False)
    credentials: Credentials
    credentials_path: Path | None
    rotated: bool
    kept_keys: tuple[str, ...]
    seconds: dict[str, float]
    # the identities and keys the board held before (the ledger names them, as fingerprints)
    replaced: tuple[CredentialEntry, ...] = field(default=(), repr=False)
    encrypted: bool = False
    keys_path: Path | None = None  # the host copy of the NVS keys (encrypted)
    scheme: str | None = None  # "flash-enc" or "hmac" when encrypted
    hmac_block: int | None = None  # the eFuse key block holding the HMAC key (hmac)


def ledger_entry(
    result: ProvisionResult, request: ProvisionRequest, offline: bool = False
) -> Entry:
    """What the ledger records of ``result``: fingerprints, never a key or the password."""
    if offline:
        action = "offline"
    elif result.rotated:
        action = "rotate"
    elif result.replaced:
        action = "reprovision"
    else:
        action = "provision"
    return Entry(
        action=action,
        mac=str(result.mac),
        identity=result.identity,
        keys=tuple(KeyPrint(e.identity, e.role, fingerprint(e.key))
                   for e in result.credentials.identities),
        operators=tuple(e.identity for e in result.credentials.identities
                        if e.role == "operator"),
        wifi_ssid=request.wifi_ssid,
        speed_lim_mm_s=request.speed_lim_mm_s,
        encrypted=result.encrypted,
        scheme=result.scheme,
        verify="offline" if offline else "passed",
        image_sha256=hashlib.sha256(result.image).hexdigest(),
        replaced_keys=tuple(KeyPrint(e.identity, e.role, fingerprint(e.key))
                            for e in result.replaced),
    )


def _progress(reporter: Reporter, phase: str) -> ProgressFn:
    return lambda done, total: reporter.progress(phase, done, total)


# -- planning ---------------------------------------------------------------------


def plan_fresh(
    request: ProvisionRequest,
    mac: MacAddress,
    existing: Layout | None,
    source: RandomSource | None = None,
) -> ProvisioningPlan:
    """A new store from the request; only the relay-fault latch survives from ``existing``.

    SAFE-RELAY: a permanent relay fault is cleared only by physical service, so
    re-provisioning must not silently clear it.
    """
    gen: Callable[[int], bytes] = (
        (lambda n: generate_psk(n, source)) if source is not None else generate_psk
    )
    identities = validate_operators(request.operator_names)
    safety = (existing or {}).get(NS_SAFETY, {})
    faults = safety.get("relay_faults")
    latch = safety.get("relay_latch")
    return ProvisioningPlan(
        robot=PskIdentity(robot_identity(mac), gen(request.key_bytes)),
        operators=tuple(PskIdentity(i, gen(request.key_bytes)) for i in identities),
        speed_lim_mm_s=request.speed_lim_mm_s,
        wifi_ssid=request.wifi_ssid,
        wifi_password=request.wifi_password,
        relay_faults=int(faults.value) if faults is not None and faults.type == "u8" else None,
        relay_latch=int(latch.value) if latch is not None and latch.type == "u8" else None,
    )


def plan_rotation(
    request: ProvisionRequest,
    mac: MacAddress,
    existing: Layout,
    source: RandomSource | None = None,
) -> Layout:
    """The board's store with only ``security/dtls_psk`` replaced (written last)."""
    identity = robot_identity(mac)
    security = existing.get(NS_SECURITY, {})
    current_id = security.get("dtls_id")
    if current_id is None or "dtls_psk" not in security:
        raise ValidationError(
            "--rotate found no robot key on the board (security/dtls_psk is missing, or an "
            "earlier run was cut short): provision it without --rotate"
        )
    if current_id.value != identity:
        raise ValidationError(
            f"the board's NVS names identity {current_id.value!r} but its MAC gives "
            f"{identity}: provision it without --rotate"
        )
    record = security.get(COMMIT_KEY)
    entries = [(ns, k, v.type, v.value) for ns, keys in existing.items() for k, v in keys.items()]
    if record is None or record.value != commit_value(entries):
        raise ValidationError(
            "--rotate found a key store from an interrupted provisioning (security/commit "
            "does not match its keys): provision it without --rotate"
        )
    key = generate_psk(request.key_bytes, source) if source else generate_psk(request.key_bytes)
    layout: Layout = {ns: dict(keys) for ns, keys in existing.items() if ns != NS_SECURITY}
    new_security = {k: v for k, v in security.items() if k not in ("dtls_id", "dtls_psk")}
    new_security["dtls_id"] = NvsValue("string", identity)
    new_security["dtls_psk"] = NvsValue("blob", key)
    layout[NS_SECURITY] = new_security
    return with_commit(layout)


class AlreadyProvisioned(ProvisioningError):
    """The board holds a complete, verified key store and the request was for fresh boards."""

    def __init__(self, identity: str, keys: tuple[CredentialEntry, ...]) -> None:
        self.identity = identity
        self.keys = keys
        super().__init__(
            f"{identity} is already provisioned (its key store verifies); nothing was written"
        )


def _verified_store(layout: Layout) -> bool:
    security = layout.get(NS_SECURITY, {})
    record = security.get(COMMIT_KEY)
    entries = [(ns, k, v.type, v.value) for ns, keys in layout.items() for k, v in keys.items()]
    return "dtls_psk" in security and record is not None and record.value == commit_value(entries)


def keys_in_layout(layout: Layout | None) -> tuple[CredentialEntry, ...]:
    """Every identity with a key in ``layout``; incomplete entries are skipped, not refused."""
    if not layout:
        return ()
    out: list[CredentialEntry] = []
    security = layout.get(NS_SECURITY, {})
    ident, key = security.get("dtls_id"), security.get("dtls_psk")
    if ident is not None and key is not None and isinstance(key.value, bytes):
        out.append(CredentialEntry(str(ident.value), key.value, "robot"))
    ops = layout.get(NS_OPERATORS, {})
    for name, item in sorted(ops.items()):
        if name.startswith("key") and isinstance(item.value, bytes):
            op_id = ops.get(f"id{name[3:]}")
            if op_id is not None:
                out.append(CredentialEntry(str(op_id.value), item.value, "operator"))
    return tuple(out)


def credentials_from_layout(
    layout: Layout, mac: MacAddress, request: ProvisionRequest
) -> Credentials:
    """Robot and operator identities with their keys, as the NVS store holds them."""
    security = layout[NS_SECURITY]
    robot_key = security["dtls_psk"].value
    assert isinstance(robot_key, bytes)
    entries = [CredentialEntry(str(security["dtls_id"].value), robot_key, "robot")]
    ops = layout.get(NS_OPERATORS, {})
    count_item = ops.get("count")
    count = int(count_item.value) if count_item is not None else 0
    for n in range(count):
        ident, key = ops.get(f"id{n}"), ops.get(f"key{n}")
        if ident is None or key is None or not isinstance(key.value, bytes):
            raise ImageBuildError(
                f"operators/count says {count} but operator {n} is incomplete: re-provision "
                "without --rotate"
            )
        entries.append(CredentialEntry(str(ident.value), key.value, "operator"))
    return Credentials(
        identities=tuple(entries), host=request.host, dtls_port=request.dtls_port, mac=str(mac)
    )


# -- offline ----------------------------------------------------------------------


def write_secret_file(path: Path, data: bytes, force: bool) -> None:
    """An image holds the keys: create it 0600, never over an existing file unless forced."""
    if path.exists() and not force:
        raise ProvisioningError(f"{path} already exists: choose another name or add --force")
    write_secret(path, data)


def dry_run(
    request: ProvisionRequest,
    mac: MacAddress,
    image_out: Path,
    nvs_size: int = DEFAULT_NVS_SIZE,
    source: RandomSource | None = None,
) -> ProvisionResult:
    """Build the image for ``mac`` offline and write it (and the credentials) to files.

    ``request.encrypt``: the image is encrypted with fresh keys, written (0600) to the
    request's keys file, default ``IMAGE-nvs-keys.bin`` beside the image; flash them with
    ``esptool write-flash --encrypt`` into an ``nvs_keys`` partition.
    """
    if request.encrypt and request.keys_file is None:
        request = replace(request, nvs_keys_file=keys_path_for(image_out))
    request.check()
    if request.rotate:
        raise ValidationError(
            "--rotate needs the board's current NVS: run it with --port, not --dry-run"
        )
    check_partition_size(nvs_size)
    plan = plan_fresh(request, mac, None, source)
    layout = plan.layout()
    t0 = time.perf_counter()
    keys = generate_nvs_keys(source or secrets.token_bytes) if request.encrypt else None
    image = build_image(layout, nvs_size, keys)
    creds = credentials_from_layout(layout, mac, request)
    staged = (
        StagedCredentials(request.credentials_out, creds, request.force)
        if request.credentials_out is not None
        else None
    )
    try:
        write_secret_file(image_out, image, request.force)
        if keys is not None:
            assert request.keys_file is not None
            write_keys_file(request.keys_file, keys)
    except BaseException:
        if staged is not None:
            staged.discard()
        raise
    path = staged.commit() if staged is not None else None
    return ProvisionResult(
        mac=mac,
        identity=plan.robot.identity,
        partition=Partition("nvs", 0x01, 0x02, 0x9000, nvs_size),
        image=image,
        credentials=creds,
        credentials_path=path,
        rotated=False,
        kept_keys=(),
        seconds={"build": time.perf_counter() - t0},
        encrypted=keys is not None,
        keys_path=request.keys_file if keys is not None else None,
    )


# -- online -----------------------------------------------------------------------


def read_nvs_partition(board: Board, reporter: Reporter) -> tuple[Partition, bytes]:
    """Find the NVS partition in the board's table at 0x8000 and read it."""
    _table, part, current = read_board_nvs(board, reporter)
    return part, current


TABLE_FIRST_READ = 0x200  # 16 rows: a typical table and its MD5 row end well inside it
_TABLE_ROW = 32
_ERASED_PAGE_MD5 = md5_hex(b"\xff" * PAGE_SIZE)


def read_partition_table(board: Board) -> bytes:
    """The table's bytes up to its end row: a short read first, the rest of 0xC00 only if
    the table runs on (every byte over the link costs, the blank tail is never needed)."""
    head = board.read_flash(PARTITION_TABLE_OFFSET, TABLE_FIRST_READ)
    for at in range(0, TABLE_FIRST_READ, _TABLE_ROW):
        if head[at : at + 2] != b"\xaa\x50":  # end row, MD5 row or damage: the table ends
            return head
    rest = PARTITION_TABLE_MAX_LEN - TABLE_FIRST_READ
    return head + board.read_flash(PARTITION_TABLE_OFFSET + TABLE_FIRST_READ, rest)


def read_used_pages(
    board: Board, offset: int, size: int, progress: ProgressFn | None = None
) -> bytes:
    """The partition's bytes, reading only its pages in use: the loader's MD5 of each page
    says which are erased (all 0xFF), and those are filled in here instead of read."""
    out = bytearray(b"\xff" * size)
    used = [
        at for at in range(0, size, PAGE_SIZE)
        if board.flash_md5(offset + at, PAGE_SIZE) != _ERASED_PAGE_MD5
    ]  # fmt: skip
    runs: list[tuple[int, int]] = []  # adjacent used pages as one read each
    for at in used:
        if runs and runs[-1][0] + runs[-1][1] == at:
            runs[-1] = (runs[-1][0], runs[-1][1] + PAGE_SIZE)
        else:
            runs.append((at, PAGE_SIZE))
    # progress over the whole partition: erased pages are done once their MD5 is known
    done = size - sum(n for _, n in runs)
    if progress is not None:
        progress(done, size)
    for at, n in runs:
        out[at : at + n] = board.read_flash(offset + at, n)
        done += n
        if progress is not None:
            progress(done, size)
    return bytes(out)


def read_board_nvs(board: Board, reporter: Reporter) -> tuple[PartitionTable, Partition, bytes]:
    """The board's partition table at 0x8000, its NVS partition and that partition's bytes."""
    try:
        table_bytes = read_partition_table(board)
    except BOARD_ERRORS as exc:
        raise BoardError(f"reading the partition table failed: {exc}") from None
    try:
        table = PartitionTable.from_binary(table_bytes, "the board's partition table at 0x8000")
        part = table.find("data", "nvs", "nvs")
    except PartitionError as exc:
        raise BoardError(str(exc)) from None
    if part.encrypted:
        raise BoardError(
            "the board's nvs partition is flagged encrypted: provision-keys writes plain NVS; "
            "use a partition table without the encrypted flag"
        )
    try:
        check_partition_size(part.size)
    except ImageBuildError as exc:
        raise BoardError(str(exc)) from None
    reporter.step(f"nvs partition at {part.offset:#x}, {part.size:#x} bytes; reading it")
    try:
        current = read_used_pages(board, part.offset, part.size, _progress(reporter, "reading"))
    except BOARD_ERRORS as exc:
        raise BoardError(f"reading the nvs partition failed: {exc}") from None
    return table, part, current


def _existing_layout(current: bytes, reporter: Reporter, rotate: bool) -> Layout | None:
    if current == b"\xff" * len(current):
        return {}
    try:
        return read_layout(current)
    except ImageBuildError as exc:
        if rotate:
            raise BoardError(
                f"--rotate cannot read the board's NVS ({exc}); it may hold a partial image "
                "from an interrupted run: provision it without --rotate"
            ) from None
        reporter.step(
            "warning: the board's current NVS is unreadable; a relay-fault latch on it (if "
            "any) cannot be carried over"
        )
        return None


def provision_board(
    board: Board,
    request: ProvisionRequest,
    reporter: Reporter | None = None,
    source: RandomSource | None = None,
) -> ProvisionResult:
    """Provision ``board``; on failure a :class:`BoardError` says what the board now holds."""
    rep: Reporter = reporter or SilentReporter()
    request.check()
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    mac = board.mac
    identity = robot_identity(mac)
    rep.step(f"board MAC {mac}, identity {identity}")
    try:
        table, part, current = read_board_nvs(board, rep)
    except BoardError:
        flash_enc = request.encrypt and request.scheme != "hmac"
        if not flash_enc or not _finish_table_write(board, request, rep):
            raise
        table, part, current = read_board_nvs(board, rep)
    seconds["read"] = time.perf_counter() - t

    t = time.perf_counter()
    enc: _Encryption | None = None
    if request.encrypt and request.scheme == "hmac":
        enc = _prepare_hmac(board, table, current, request, rep, source)
        existing = enc.existing
    elif request.encrypt:
        enc = _prepare_encryption(board, table, current, request, rep, source)
        existing = enc.existing
    else:
        if keys_partition_of(table) is not None:
            raise BoardError(
                "the board's NVS is encrypted (its table has an nvs_keys partition): a plain "
                "store would not mount; add --encrypt"
            )
        existing = _existing_layout(current, rep, request.rotate)
    leftover = _interrupted_run(request, mac, existing, rep)
    if leftover is not None:
        target = request.credentials_out or leftover.target
        installed = install(leftover, target, request.force)
        rep.step(f"finished the interrupted run: {installed} holds the board's credentials")
        return ProvisionResult(
            mac=mac,
            identity=leftover.identity,
            partition=part,
            image=current,
            credentials=leftover.credentials,
            credentials_path=installed,
            rotated=False,
            kept_keys=(),
            seconds=seconds,
            encrypted=enc is not None,
        )
    if request.fresh_only and not request.rotate and existing and _verified_store(existing):
        raise AlreadyProvisioned(identity, keys_in_layout(existing))
    kept: tuple[str, ...] = ()
    if request.rotate:
        if existing is None:
            raise BoardError(
                "--rotate cannot read the board's encrypted NVS: this host has no keys file "
                "that decrypts it (give --nvs-keys FILE, or --hmac-key-file FILE with "
                "--scheme hmac), or provision it without --rotate"
            )
        layout = plan_rotation(request, mac, existing, source)
        kept = tuple(
            f"{ns}/{key}"
            for ns, keys in layout.items()
            for key in keys
            if (ns, key) not in ((NS_SECURITY, "dtls_psk"), (NS_SECURITY, COMMIT_KEY))
        )
    else:
        layout = plan_fresh(request, mac, existing, source).layout()
    try:
        image = build_image(layout, part.size, None if enc is None else enc.keys)
    except ImageBuildError as exc:
        raise BoardError(str(exc)) from None
    creds = credentials_from_layout(layout, mac, request)
    staged = (
        StagedCredentials(request.credentials_out, creds, request.force)
        if request.credentials_out is not None
        else None
    )
    seconds["build"] = time.perf_counter() - t
    try:
        if enc is not None:
            if enc.hmac_key is not None:
                seconds.update(_burn_hmac_key(board, enc, rep))
            else:
                seconds.update(_write_encryption(board, table, enc, rep))
            seconds.update(_flash_and_verify(
                board, part, current, image, rep, request.verify,
                image_plain=decrypt_partition(image, enc.keys),
                current_plain=enc.current_plain,
                current_unknown=enc.current_plain is None and current != b"\xff" * len(current),
            ))
        else:
            seconds.update(_flash_and_verify(board, part, current, image, rep, request.verify))
    except BaseException:
        if staged is not None:
            staged.discard()
        raise
    path: Path | None = None
    if staged is not None:
        try:
            path = staged.commit()
        except ProvisioningError as exc:
            raise ProvisioningError(f"{exc} ({BoardState.PROVISIONED.value})") from None
    if enc is not None and request.hmac_key_file is None:
        # the board verified on these keys: the previous copy (ours) is no longer needed
        with contextlib.suppress(OSError):
            previous_keys_path(enc.keys_path).unlink()
    return ProvisionResult(
        mac=mac,
        identity=identity,
        partition=part,
        image=image,
        credentials=creds,
        credentials_path=path,
        rotated=request.rotate,
        kept_keys=kept,
        seconds=seconds,
        replaced=keys_in_layout(existing),
        encrypted=enc is not None,
        keys_path=None if enc is None else enc.keys_path,
        scheme=None if enc is None else request.scheme,
        hmac_block=None if enc is None else enc.hmac_block,
    )


@dataclass(frozen=True)
class _Encryption:
    """The encrypted run's plan: the XTS keys, whether the board gets them written, the
    store it holds now (plaintext, if this host could decrypt it)."""

    keys: NvsSecurityKeys = field(repr=False)
    keys_path: Path
    write_keys: bool
    new_table: PartitionTable | None
    existing: Layout | None
    current_plain: bytes | None = field(repr=False)
    # the HMAC scheme: the eFuse key, its block, and whether this run burns it
    hmac_key: bytes | None = field(default=None, repr=False)
    hmac_block: int | None = None
    burn: bool = False
    save_key: bool = False  # the key is new here: its host copy is written before the burn


def _read_key_blocks(board: Board) -> tuple[KeyBlockState, ...]:
    try:
        return board.efuse_key_blocks()
    except BOARD_ERRORS as exc:
        raise BoardError(f"reading the board's eFuses failed: {exc}") from None


def _prepare_hmac(
    board: Board,
    table: PartitionTable,
    current: bytes,
    request: ProvisionRequest,
    rep: Reporter,
    source: RandomSource | None,
) -> _Encryption:
    """The HMAC scheme's plan: which eFuse key (the board's, or a new one to burn in the
    first unused key block) and what the store holds now. Writes nothing."""
    key_path = request.hmac_key_path
    if key_path is None:
        raise ValidationError("--scheme hmac needs --credentials-out or --hmac-key-file (where "
                              "the host copy of the eFuse HMAC key is)")
    if keys_partition_of(table) is not None:
        raise BoardError(
            "the board's table has an nvs_keys partition (the flash-encryption scheme): its "
            "firmware reads the NVS keys from there; use --scheme flash-enc"
        )
    blocks = _read_key_blocks(board)
    burned = next((b for b in blocks if b.purpose == "HMAC_UP"), None)
    wanted = request.hmac_key_block
    if wanted is not None:
        if burned is not None and burned.index != wanted:
            raise BoardError(
                f"the board's HMAC_UP key is in eFuse BLOCK_KEY{burned.index}, not the "
                f"--hmac-key-block {wanted} asked for; eFuse bits are write-once: build the "
                f"firmware with CONFIG_NVS_SEC_HMAC_EFUSE_KEY_ID={burned.index}"
            )
        if burned is None and not blocks[wanted].unused:
            raise BoardError(
                f"eFuse BLOCK_KEY{wanted} is already used (purpose {blocks[wanted].purpose}"
                f"{', read-protected' if blocks[wanted].read_protected else ''}): it cannot "
                "take the HMAC key; choose another --hmac-key-block"
            )
    candidates: list[bytes] = []
    paths = [key_path] if request.hmac_key_file is not None else [
        key_path, previous_keys_path(key_path)]
    for path in paths:
        if path.exists() or path == request.hmac_key_file:
            try:
                candidates.append(read_hmac_key(path))
            except ProvisioningError as exc:
                if path == request.hmac_key_file:
                    raise ValidationError(str(exc)) from None
                rep.step(f"warning: {exc}; not used")
    blank = current == b"\xff" * len(current)
    found = None if blank else read_with_keys(current, [hmac_nvs_keys(k) for k in candidates])
    key: bytes
    existing: Layout | None
    current_plain: bytes | None = None
    if found is not None:
        existing = found[0]
        current_plain = decrypt_partition(current, found[1])
        key = next(k for k in candidates if hmac_nvs_keys(k) == found[1])
    else:
        plain = None if blank else plain_layout(current)
        existing = {} if blank else plain
        if plain is not None:
            current_plain = current  # a plain store being converted: its latch survives
        elif not blank and not request.rotate:
            rep.step(
                "warning: the board's NVS is encrypted with keys this host does not hold; a "
                "relay-fault latch on it (if any) cannot be carried over"
            )
        if burned is not None:
            if not candidates:
                raise BoardError(
                    f"the board's eFuse BLOCK_KEY{burned.index} already holds an HMAC_UP key "
                    "and this host has no copy of it (give --hmac-key-file FILE); eFuse bits "
                    "are write-once, so it cannot be replaced"
                )
            key = candidates[0]
            if not blank:
                rep.step(
                    f"warning: the board's store does not decrypt with {paths[0]}; using it "
                    f"as the key in BLOCK_KEY{burned.index}, which cannot be read back to "
                    "check (read-protected): if it is not that key the board boots "
                    "unprovisioned"
                )
        else:
            key = candidates[0] if request.hmac_key_file is not None else (
                source or secrets.token_bytes)(KEY_BYTES)
    if burned is not None:
        rep.step(f"the board's HMAC key is in eFuse BLOCK_KEY{burned.index}: kept")
        return _Encryption(hmac_nvs_keys(key), key_path, False, None, existing, current_plain,
                           key, burned.index, burn=False)
    free = blocks[wanted] if wanted is not None else next((b for b in blocks if b.unused), None)
    if free is None:
        raise BoardError(
            "every eFuse key block of this board is used (none is free for the HMAC key): "
            "it cannot take the HMAC scheme; use --scheme flash-enc"
        )
    return _Encryption(hmac_nvs_keys(key), key_path, False, None, existing, current_plain,
                       key, free.index, burn=True,
                       save_key=request.hmac_key_file is None)


def _burn_hmac_key(board: Board, enc: _Encryption, rep: Reporter) -> dict[str, float]:
    """The host copy first (it may be the only one anywhere), then espefuse's burn-key, then
    a read of the eFuses: the block must now be HMAC_UP, read-protected, reading zeros."""
    t = time.perf_counter()
    if not enc.burn:
        return {}
    assert enc.hmac_key is not None and enc.hmac_block is not None
    if enc.save_key:
        if enc.keys_path.exists():
            with contextlib.suppress(OSError):
                os.replace(enc.keys_path, previous_keys_path(enc.keys_path))
        write_secret(enc.keys_path, enc.hmac_key)
    rep.step(f"burning the HMAC key into eFuse BLOCK_KEY{enc.hmac_block} (purpose HMAC_UP, "
             "read-protected; this cannot be undone)")
    try:
        board.burn_hmac_key(enc.hmac_block, enc.hmac_key)
        after = _read_key_blocks(board)[enc.hmac_block]
    except BOARD_ERRORS as exc:
        raise BoardError(f"burning the HMAC key failed: {exc}", BoardState.PARTIAL) from None
    except KeyboardInterrupt:
        raise BoardError("interrupted while burning the HMAC key", BoardState.PARTIAL
                         ) from None
    if after.purpose != "HMAC_UP" or not after.read_protected or not after.reads_as_zeros:
        raise BoardError(
            f"eFuse BLOCK_KEY{enc.hmac_block} did not read back as a read-protected HMAC_UP "
            f"key (purpose {after.purpose}, read-protected {after.read_protected}): do not "
            "use this board for the HMAC scheme", BoardState.PARTIAL
        )
    return {"efuse": time.perf_counter() - t}


def _prepare_encryption(
    board: Board,
    table: PartitionTable,
    current: bytes,
    request: ProvisionRequest,
    rep: Reporter,
    source: RandomSource | None,
) -> _Encryption:
    """Reads nothing more from the board; decides the keys and what the store holds now."""
    keys_path = request.keys_file
    if keys_path is None:
        raise ValidationError("--encrypt needs --credentials-out or --nvs-keys (where the "
                              "host copy of the NVS keys goes)")
    try:
        enabled = board.flash_encryption_enabled()
    except BOARD_ERRORS as exc:
        raise BoardError(f"reading the board's eFuses failed: {exc}") from None
    if not enabled:
        raise BoardError(
            "flash encryption is not enabled on this board (no XTS key in eFuse), so its "
            "nvs_keys partition would be readable in the clear: enable flash encryption in "
            "the bootloader first (the emulator: rig emulate --flash-encryption)"
        )
    candidates: list[NvsSecurityKeys] = []
    for path in (keys_path, previous_keys_path(keys_path)):
        if path.exists():
            try:
                candidates.append(read_keys_file(path))
            except ProvisioningError as exc:
                rep.step(f"warning: {exc}; not used")
    kp = keys_partition_of(table)
    blank = current == b"\xff" * len(current)
    found = None if blank else read_with_keys(current, candidates)
    existing: Layout | None
    current_plain: bytes | None = None
    if blank:
        existing = {}
    elif found is not None:
        existing = found[0]
        current_plain = decrypt_partition(current, found[1])
    elif kp is None and (plain := plain_layout(current)) is not None:
        existing = plain  # a plain store being converted: its relay latch is carried over
        current_plain = current
    else:
        existing = None  # (--rotate then refuses in provision_board)
        if not request.rotate:
            rep.step(
                "warning: the board's NVS is encrypted with keys this host does not hold; a "
                "relay-fault latch on it (if any) cannot be carried over"
            )
    if kp is not None and found is not None:
        # the board's key partition holds the keys that decrypt its store: keep them
        return _Encryption(found[1], keys_path, False, None, existing, current_plain)
    gen = source or secrets.token_bytes
    new_table = None if kp is not None else table_with_keys_partition(table, board.flash_size)
    return _Encryption(generate_nvs_keys(gen), keys_path, True, new_table, existing,
                       current_plain)


def _finish_table_write(board: Board, request: ProvisionRequest, rep: Reporter) -> bool:
    """A table this host wrote for --encrypt, written again when the board's is unreadable
    (a cut while writing it: one erased-then-written sector, so it can be left half done)."""
    keys_path = request.keys_file
    path = None if keys_path is None else table_path_for(keys_path)
    if path is None or not path.is_file():
        return False
    data = path.read_bytes()
    try:
        PartitionTable.from_binary(data, str(path)).find("data", "nvs", "nvs")
    except PartitionError:
        return False
    rep.step(f"the board's partition table is unreadable: writing again the one an earlier "
             f"--encrypt run was writing ({path})")
    try:
        board.write_flash(PARTITION_TABLE_OFFSET, data, _progress(rep, "table"))
    except BOARD_ERRORS as exc:
        raise BoardError(f"writing the partition table failed: {exc}", BoardState.PARTIAL
                         ) from None
    return True


def _write_encryption(
    board: Board, table: PartitionTable, enc: _Encryption, rep: Reporter
) -> dict[str, float]:
    """The partition table with nvs_keys (if new), then the keys through the chip's
    flash encryption. The host copy is written first: it may be the only one this host gets."""
    t = time.perf_counter()
    if not enc.write_keys:
        return {}
    final = enc.new_table or table
    kp = keys_partition_of(final)
    assert kp is not None
    if enc.keys_path.exists():
        # kept until the board verifies: a re-run after a cut may need it to read the store
        with contextlib.suppress(OSError):
            os.replace(enc.keys_path, previous_keys_path(enc.keys_path))
    write_keys_file(enc.keys_path, enc.keys)
    if enc.new_table is not None:
        write_secret_file(table_path_for(enc.keys_path), enc.new_table.to_binary(), force=True)
    try:
        if enc.new_table is not None:
            rep.step(f"adding partition {kp.label} (nvs_keys, encrypted) at {kp.offset:#x}")
            board.write_flash(PARTITION_TABLE_OFFSET, enc.new_table.to_binary(),
                              _progress(rep, "table"))
        rep.step(f"writing the NVS keys through the chip's flash encryption at {kp.offset:#x}")
        data = enc.keys.keys_partition()
        board.write_flash_encrypted(kp.offset, data, _progress(rep, "keys"))
        back = board.read_flash(kp.offset, len(data))
    except BOARD_ERRORS as exc:
        raise BoardError(f"writing the nvs_keys partition failed: {exc}", BoardState.PARTIAL
                         ) from None
    except KeyboardInterrupt:
        raise BoardError("interrupted while writing the keys", BoardState.PARTIAL) from None
    # The host cannot decrypt it (only the chip can); it can see that it is not in the clear
    if back == data or back == b"\xff" * len(back) or enc.keys.eky in back:
        raise BoardError(
            "the nvs_keys partition did not come back encrypted: the board's flash "
            "encryption is not working; do not use it for encrypted NVS", BoardState.PARTIAL
        )
    return {"keys": time.perf_counter() - t}


def _interrupted_run(
    request: ProvisionRequest, mac: MacAddress, existing: Layout | None, rep: Reporter
) -> Leftover | None:
    """The leftover to finish (``--resume``), after removing leftovers whose keys never
    reached the board; raises :class:`InterruptedRunFound` when one is found without
    ``--resume``, so that nothing overwrites the only copy of the board's keys."""
    out = request.credentials_out
    folder = out.parent if out is not None and str(out.parent) else Path(".")
    held = None
    for leftover in find_leftovers(folder, mac):
        if board_holds(leftover, existing):
            held = held or leftover
        elif remove_stale(leftover):
            rep.step(
                f"removed {leftover.path}: the credentials of an interrupted run whose keys "
                "never reached the board"
            )
    if held is not None:
        if request.resume:
            return held
        raise InterruptedRunFound(held)
    if request.resume:
        raise ProvisioningError(
            f"--resume: no interrupted run of this board to finish in {folder} (its hidden "
            f".NAME.xxxxxxxx.tmp file is gone, or its keys are not on the board); nothing "
            "was written"
        )
    return None


def _flash_and_verify(
    board: Board,
    part: Partition,
    current: bytes,
    image: bytes,
    rep: Reporter,
    verify: str = "md5",
    image_plain: bytes | None = None,
    current_plain: bytes | None = None,
    current_unknown: bool = False,
) -> dict[str, float]:
    seconds = {"write": 0.0, "verify": 0.0}
    problem = ""
    for attempt in range(1, WRITE_ATTEMPTS + 1):
        t = time.perf_counter()
        try:
            # old commit erased first, the store next, its commit record last: a power cut
            # anywhere leaves the old store, the new one, or "provisioning interrupted"
            plan = write_plan(current, image, image_plain, current_plain, current_unknown)
            for offset, data in plan:
                board.write_flash(part.offset + offset, data, _progress(rep, "flashing"))
        except BOARD_ERRORS as exc:
            raise BoardError(
                f"writing the nvs partition failed: {exc}", BoardState.PARTIAL
            ) from None
        except KeyboardInterrupt:
            raise BoardError("interrupted while writing", BoardState.PARTIAL) from None
        seconds["write"] += time.perf_counter() - t
        t = time.perf_counter()
        want = md5_hex(image)
        verifying = _progress(rep, "verifying")
        try:
            device_md5 = board.flash_md5(part.offset, part.size)
            verifying(part.size, part.size)  # the board hashed every byte of the partition
            # the bytes come back only when asked, or to find what differs
            back = (
                board.read_flash(part.offset, part.size, verifying)
                if verify == "readback" or device_md5 != want
                else image
            )
        except BOARD_ERRORS as exc:
            raise BoardError(
                f"reading the nvs partition back failed: {exc}", BoardState.PARTIAL
            ) from None
        except KeyboardInterrupt:
            raise BoardError("interrupted while verifying", BoardState.PARTIAL) from None
        seconds["verify"] += time.perf_counter() - t
        if back == image and device_md5 == want:
            return seconds
        current = back
        # a second attempt writes over what this one left (the store is ours now)
        current_plain, current_unknown = image_plain, False
        bad = next((i for i, (a, b) in enumerate(zip(back, image, strict=True)) if a != b), None)
        problem = (
            f"first differing byte at {part.offset + bad:#x}"
            if bad is not None
            else "the board's MD5 of the partition differs from the image's"
        )
        if attempt < WRITE_ATTEMPTS:
            rep.step(f"verify failed ({problem}); writing again")
    raise BoardError(
        f"the nvs partition did not read back as written ({problem})", BoardState.PARTIAL
    )
