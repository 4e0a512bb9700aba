"""Encrypted NVS for ``provision-keys --encrypt``: the XTS keys, their host copy, the table.

ESP-IDF's flash-encryption-based scheme (the default, docs/provisioning.md says why): the
NVS entries are XTS-AES-256 encrypted with two 32-byte keys (Espressif's generator in its
encrypt mode does that to the image), and those keys live in an ``nvs_keys`` partition
flagged ``encrypted``, written with the chip's encrypted write so the flash holds it as
flash-encryption ciphertext. The host keeps its own copy of the keys (the generator's
4096-byte keys-file format, mode 0600) beside the credentials file: ``inspect``, ``--rotate``
and the relay-latch carry-over need them to read the board's store, which the host otherwise
cannot (that is the point).

The HMAC-based scheme (``--scheme hmac``): no ``nvs_keys`` partition; the board derives the
XTS keys at boot with its HMAC peripheral from a 256-bit eFuse key of purpose HMAC_UP, which
provisioning burns (read-protected) with espefuse. The host keeps that HMAC key
(``NAME-hmac-key.bin``, 0600), from which it derives the same XTS keys.

Pure functions over bytes and files; knows nothing of esptool.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Callable, Sequence
from pathlib import Path

from firmware_ref.nvs.encrypted import (
    KEYS_PARTITION_SIZE,
    NvsKeysError,
    NvsSecurityKeys,
    decrypt_partition,
    parse_keys_partition,
)
from firmware_ref.nvs.format import (
    BITMAP_OFFSET,
    BITMAP_SIZE,
    ENTRY_COUNT,
    PAGE_SIZE,
    bitmap_states,
)
from firmware_ref.nvs.sec_provider import keys_from_hmac
from firmware_ref.partitions import (
    FLAG_ENCRYPTED,
    SUBTYPE_DATA_NVS_KEYS,
    TYPE_DATA,
    Partition,
    PartitionInvalid,
    PartitionTable,
)
from provisioning.errors import ImageBuildError, ProvisioningError
from provisioning.image import Layout, read_layout
from provisioning.secret_file import write_secret

KEYS_LABEL = "nvs_key"  # the label of ESP-IDF's partitions_*_encr_nvs.csv tables
KEY_BYTES = 32


def generate_nvs_keys(source: Callable[[int], bytes]) -> NvsSecurityKeys:
    """Two fresh 32-byte keys (data and tweak), as the generator's ``generate-key`` makes."""
    return NvsSecurityKeys(source(KEY_BYTES), source(KEY_BYTES))


def keys_partition_of(table: PartitionTable) -> Partition | None:
    for p in table:
        if p.type == TYPE_DATA and p.subtype == SUBTYPE_DATA_NVS_KEYS:
            return p
    return None


def table_with_keys_partition(table: PartitionTable, flash_size: int) -> PartitionTable:
    """``table`` plus a 4 KiB ``nvs_key`` (data, nvs_keys, encrypted) after its last
    partition, as ESP-IDF's encrypted-NVS tables place it."""
    if keys_partition_of(table) is not None:
        return table
    end = max((p.end for p in table), default=0x9000)
    offset = -(-end // 0x1000) * 0x1000
    if offset + KEYS_PARTITION_SIZE > flash_size:
        raise ProvisioningError(
            f"no room for the nvs_keys partition after 0x{end:x} in the {flash_size:#x}-byte "
            "flash: shrink a partition in the board's table"
        )
    new = Partition(KEYS_LABEL, TYPE_DATA, SUBTYPE_DATA_NVS_KEYS, offset, KEYS_PARTITION_SIZE,
                    FLAG_ENCRYPTED)
    out = PartitionTable((*table.partitions, new), table.has_md5)
    try:
        out.to_binary()
    except PartitionInvalid as exc:
        raise ProvisioningError(f"cannot add the nvs_keys partition: {exc}") from None
    return out


def read_keys_file(path: Path) -> NvsSecurityKeys:
    """A keys file (the generator's format, or this tool's copy), refusing anything else."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ProvisioningError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        return parse_keys_partition(data)
    except NvsKeysError as exc:
        raise ProvisioningError(f"{path} is not an NVS keys file: {exc}") from None


def write_keys_file(path: Path, keys: NvsSecurityKeys) -> None:
    """Create or replace ``path`` with ``keys`` (0600, written whole, then renamed)."""
    write_secret(path, keys.keys_partition())


class _SoftwareHmac:
    """HMAC-SHA256 on the host, with the key the board's eFuse block holds (the HMAC
    scheme's derivation, for inspecting an image whose HMAC key this host has)."""

    def __init__(self, key: bytes) -> None:
        self._key = key

    def hmac_upstream(self, key_id: int, message: bytes) -> bytes:
        return hmac.new(self._key, message, hashlib.sha256).digest()


def read_hmac_key_file(path: Path) -> NvsSecurityKeys:
    """The XTS keys the HMAC scheme derives from the 32-byte eFuse key in ``path``."""
    return hmac_nvs_keys(read_hmac_key(path))


SCHEMES = ("flash-enc", "hmac")
DEFAULT_SCHEME = "flash-enc"


def read_hmac_key(path: Path) -> bytes:
    """The 32-byte eFuse HMAC key in ``path`` (raw, as espefuse burn-key takes it)."""
    try:
        key = path.read_bytes()
    except OSError as exc:
        raise ProvisioningError(f"cannot read {path}: {exc.strerror or exc}") from None
    if len(key) != KEY_BYTES:
        raise ProvisioningError(
            f"{path} holds {len(key)} bytes: an eFuse HMAC key is {KEY_BYTES} bytes"
        )
    if key == bytes(KEY_BYTES):
        raise ProvisioningError(f"{path} holds an all-zero key: not an HMAC key")
    return key


def hmac_nvs_keys(key: bytes) -> NvsSecurityKeys:
    """The XTS keys the board's HMAC peripheral derives from eFuse key ``key`` at boot
    (nvs_sec_provider's seeds; the generator's --key_protect_hmac derives the same)."""
    return keys_from_hmac(_SoftwareHmac(key), 0)


def hmac_key_path_for(credentials: Path) -> Path:
    """Where the host copy of a board's eFuse HMAC key goes: ``NAME-hmac-key.bin``."""
    return credentials.with_name(f"{credentials.stem}-hmac-key.bin")


def keys_path_for(credentials: Path) -> Path:
    """Where the host copy of a board's NVS keys goes: ``NAME-nvs-keys.bin`` beside it."""
    return credentials.with_name(f"{credentials.stem}-nvs-keys.bin")


def table_path_for(keys_path: Path) -> Path:
    """Where the table an --encrypt run writes is kept, so a re-run can finish a cut write."""
    stem = keys_path.name.removesuffix(".bin").removesuffix("-nvs-keys")
    return keys_path.with_name(f"{stem}-partitions.bin")


def previous_keys_path(path: Path) -> Path:
    return path.with_name(f"{path.name}.old")


def count_written_entries(image: bytes) -> int:
    """Entries marked written in the page bitmaps: what anyone sees without the keys."""
    written = 0
    for page in range(0, len(image) - len(image) % PAGE_SIZE, PAGE_SIZE):
        states = bitmap_states(image[page + BITMAP_OFFSET : page + BITMAP_OFFSET + BITMAP_SIZE])
        written += sum(1 for s in states[:ENTRY_COUNT] if s == 0b10)
    return written


def _entries(layout: Layout) -> int:
    return sum(len(keys) for keys in layout.values())


def read_with_keys(
    image: bytes, candidates: Sequence[NvsSecurityKeys]
) -> tuple[Layout, NvsSecurityKeys] | None:
    """The store read with the first candidate that decrypts it (its entries pass their
    CRCs), or None when none does (wrong keys read as nothing at all)."""
    for keys in candidates:
        try:
            layout = read_layout(decrypt_partition(image, keys))
        except ImageBuildError:
            continue
        if _entries(layout):
            return layout, keys
    return None


def plain_layout(image: bytes) -> Layout | None:
    """The store read as plain NVS, or None when it holds no readable entry."""
    try:
        layout = read_layout(image)
    except ImageBuildError:
        return None
    return layout if _entries(layout) else None
