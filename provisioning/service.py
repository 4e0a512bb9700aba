"""``provision-keys service clear-relay-fault``: the technician's service action on a board.

SAFE-RELAY: the firmware counts each relay fault in NVS (``safety/relay_faults``) and latches
``SAFETY_RELAY_FAULT`` (``safety/relay_latch`` = 1) at the third; nothing the robot hears over
the air or from its button clears that. Physical service does: with the relay repaired, the
technician connects the USB cable and this rewrites only those two entries to 0 through the
ROM loader, with the same image builder and the same power-loss-safe write order as
provisioning (``--rotate`` is the same read-modify-write of the store, one key changed), then
resets the board, which boots afresh and runs its relay self-test.

Every other key (PSKs, operators, Wi-Fi, speed limit, the commit record) keeps its value; an
encrypted store needs the key material that decrypts it. Talks to a board only through
:class:`provisioning.flasher.Board`; prints nothing (a :class:`~provisioning.flow.Reporter`
does) and no key ever reaches a message.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace

from firmware_ref.nvs.encrypted import NvsSecurityKeys, decrypt_partition
from firmware_ref.partitions import Partition
from provisioning.credentials import CredentialEntry
from provisioning.encryption import keys_partition_of, read_with_keys
from provisioning.errors import BoardError, ImageBuildError, ValidationError
from provisioning.flasher import Board
from provisioning.flow import (
    Reporter,
    SilentReporter,
    _existing_layout,
    _flash_and_verify,
    _verified_store,
    keys_in_layout,
    read_board_nvs,
)
from provisioning.identity import MacAddress, robot_identity
from provisioning.image import NS_SAFETY, Layout, NvsValue, build_image, read_layout, with_commit
from provisioning.ledger import Entry, KeyPrint, fingerprint

KEY_FAULTS = "relay_faults"
KEY_LATCH = "relay_latch"
ACTION = "service-clear-relay-fault"


@dataclass(frozen=True)
class RelayRecord:
    """The relay fault history an NVS store holds (absent keys read as the firmware reads
    them: no fault, not latched); ``raw`` is each entry as stored, None when absent."""

    count: int
    latched: bool
    raw: tuple[NvsValue | None, NvsValue | None]

    @property
    def clear(self) -> bool:
        """Nothing to service: no fault counted and no latch (absent or stored as 0)."""
        return all(item is None or (item.type == "u8" and item.value == 0) for item in self.raw)


def relay_record(layout: Layout) -> RelayRecord:
    safety = layout.get(NS_SAFETY, {})
    faults, latch = safety.get(KEY_FAULTS), safety.get(KEY_LATCH)
    count = int(faults.value) if faults is not None and isinstance(faults.value, int) else 0
    latched = latch is not None and latch.value != 0
    return RelayRecord(count, latched, (faults, latch))


def plan_clear_relay_fault(existing: Layout) -> Layout:
    """``existing`` with ``safety/relay_faults`` and ``safety/relay_latch`` set to u8 0 and
    every other key as it is (the commit record covers neither, so it keeps its value)."""
    if not _verified_store(existing):
        raise ValidationError(
            "the board's key store does not verify (never provisioned, or a provisioning was "
            "cut short): provision it first (the relay latch is carried over), then service it"
        )
    layout: Layout = {ns: dict(keys) for ns, keys in existing.items()}
    safety = dict(layout.get(NS_SAFETY, {}))
    safety[KEY_FAULTS] = NvsValue("u8", 0)
    safety[KEY_LATCH] = NvsValue("u8", 0)
    layout[NS_SAFETY] = safety
    return with_commit(layout)


@dataclass(frozen=True)
class ServiceResult:
    mac: MacAddress
    identity: str
    partition: Partition
    before: RelayRecord
    written: bool  # False: nothing was recorded, nothing written
    encrypted: bool
    image: bytes = field(repr=False)
    keys: tuple[CredentialEntry, ...] = field(repr=False, default=())
    wifi_ssid: str | None = None
    speed_lim_mm_s: int | None = None


def clear_relay_fault(
    board: Board, keys: NvsSecurityKeys | None = None, reporter: Reporter | None = None
) -> ServiceResult:
    """Clear the relay fault count and latch in ``board``'s NVS, verified by the loader's MD5
    and by reading the written image back; a :class:`BoardError` says what the board holds."""
    rep: Reporter = reporter or SilentReporter()
    mac = board.mac
    identity = robot_identity(mac)
    rep.step(f"board MAC {mac}, identity {identity}")
    table, part, current = read_board_nvs(board, rep)
    blank = current == b"\xff" * len(current)
    # the flash-encryption scheme shows in the table (nvs_keys); the HMAC scheme does not, so
    # given key material that decrypts the store also means an encrypted board
    encrypted = keys_partition_of(table) is not None or (
        keys is not None and not blank and read_with_keys(current, [keys]) is not None
    )
    current_plain: bytes | None = None
    existing: Layout | None
    if encrypted:
        if keys is None:
            raise ValidationError(
                "the board's NVS is encrypted (its table has an nvs_keys partition): give "
                "--nvs-keys FILE or --hmac-key FILE, the key material provision-keys used"
            )
        found = None if blank else read_with_keys(current, [keys])
        if found is None and not blank:
            raise ValidationError(
                "the given keys decrypt none of the board's NVS entries (wrong keys file)"
            )
        existing = {} if found is None else found[0]
        current_plain = decrypt_partition(current, keys) if found is not None else current
    else:
        try:
            existing = _existing_layout(current, rep, rotate=True)
        except BoardError:
            existing = None
        # HMAC-scheme ciphertext parses as a store with no verified entry (a bad CRC each)
        readable = existing is not None and (blank or _verified_store(existing))
        if keys is not None:
            raise ValidationError(
                "the board's NVS is not encrypted: drop --nvs-keys/--hmac-key" if readable
                else "the given keys decrypt none of the board's NVS entries (wrong key file)"
            )
        if not readable:
            raise BoardError(
                "cannot read a provisioned store in the board's NVS: if it was provisioned with "
                "--encrypt --scheme hmac, give --hmac-key FILE (the board's eFuse HMAC key "
                "file); otherwise the store is damaged: provision the board again"
            )
        assert existing is not None
    before = relay_record(existing)
    wifi = existing.get("wifi", {}).get("ssid")
    speed = existing.get(NS_SAFETY, {}).get("speed_lim")
    result = ServiceResult(
        mac=mac, identity=identity, partition=part, before=before, written=False,
        encrypted=encrypted, image=current, keys=keys_in_layout(existing),
        wifi_ssid=None if wifi is None else str(wifi.value),
        speed_lim_mm_s=int(speed.value) if speed is not None and isinstance(speed.value, int)
        else None,
    )
    if before.clear:
        rep.step("no relay fault is recorded (count 0, no latch): nothing to write")
        return result
    layout = plan_clear_relay_fault(existing)
    try:
        image = build_image(layout, part.size, keys if encrypted else None)
    except ImageBuildError as exc:
        raise BoardError(str(exc)) from None
    rep.step(f"relay faults {before.count}, latch {int(before.latched)}: writing count 0, "
             "latch 0 (every other key kept)")
    if encrypted:
        assert keys is not None
        _flash_and_verify(board, part, current, image, rep, "md5",
                          image_plain=decrypt_partition(image, keys),
                          current_plain=current_plain)
        plain = decrypt_partition(image, keys)
    else:
        _flash_and_verify(board, part, current, image, rep, "md5")
        plain = image
    after = relay_record(read_layout(plain))
    if after.count != 0 or after.latched:  # build_image proved it; said rather than assumed
        raise BoardError("the written store does not read back with the relay fault cleared")
    return replace(result, written=True, image=image)


def ledger_entry(result: ServiceResult) -> Entry:
    """The service as the ledger records it: the keys the board still holds (fingerprints)."""
    return Entry(
        action=ACTION,
        mac=str(result.mac),
        identity=result.identity,
        keys=tuple(KeyPrint(e.identity, e.role, fingerprint(e.key)) for e in result.keys),
        operators=tuple(e.identity for e in result.keys if e.role == "operator"),
        wifi_ssid=result.wifi_ssid,
        speed_lim_mm_s=result.speed_lim_mm_s,
        encrypted=result.encrypted,
        verify="passed" if result.written else "unchanged",
        image_sha256=hashlib.sha256(result.image).hexdigest(),
    )
