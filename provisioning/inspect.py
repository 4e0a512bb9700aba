"""``provision-keys inspect``: every namespace and key of an NVS image, a flash dump or a board.

**Contract** (``--json --show-secrets``): one JSON object ``{namespace: {key: {"type": T,
"value": V}}}``, T in ``u8 i8 u16 i16 u32 i32 u64 i64 string blob``, integers as numbers,
strings as strings, blobs as lower-case hex. Without ``--show-secrets`` PSK blobs and the Wi-Fi
password are redacted (``"value": null, "redacted": true``, plus ``"length"`` for blobs).
Knows nothing of how an image is built.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_ref.nvs.encrypted import NvsSecurityKeys, decrypt_partition
from firmware_ref.nvs.format import HEADER_SIZE, PageHeader, PageState
from firmware_ref.partitions import (
    PARTITION_TABLE_MAX_LEN,
    PARTITION_TABLE_OFFSET,
    PartitionError,
    PartitionTable,
)
from provisioning.encryption import count_written_entries, plain_layout, read_with_keys
from provisioning.errors import ImageBuildError, ProvisioningError
from provisioning.image import PAGE_SIZE, Layout, NvsValue, is_secret, read_layout

PAGE_STATE_NAMES = {int(s): s.name.lower() for s in PageState}
_PORT_RE = re.compile(r"^([a-z0-9+]+://|/dev/|COM\d+$)", re.IGNORECASE)


@dataclass(frozen=True)
class Source:
    description: str
    partition_image: bytes = field(repr=False)
    # the board's table has an nvs_keys partition: the store is encrypted (flash-enc scheme)
    encrypted: bool = False


def clear_summary(image: bytes) -> dict[str, Any]:
    """What an encrypted NVS partition shows without its keys: page headers and bitmaps.

    ESP-IDF encrypts only the entries, so page states, sequence numbers and how many entries
    are written are in the clear; namespaces, keys and values are not.
    """
    pages = []
    for at in range(0, len(image) - len(image) % PAGE_SIZE, PAGE_SIZE):
        page = image[at : at + PAGE_SIZE]
        if page == b"\xff" * PAGE_SIZE:
            pages.append({"page": at // PAGE_SIZE, "state": "empty"})
            continue
        header = PageHeader.from_bytes(page[:HEADER_SIZE])
        pages.append({
            "page": at // PAGE_SIZE,
            "state": PAGE_STATE_NAMES.get(header.state, f"0x{header.state:08x}"),
            "seq": header.seq,
            "entries_written": count_written_entries(page),
        })
    return {"encrypted": True, "pages": pages, "entries_written": count_written_entries(image)}


def decrypted_source(source: Source, keys: NvsSecurityKeys) -> Source:
    """``source`` decrypted with ``keys``; refuses keys that decrypt none of its entries."""
    image = source.partition_image
    if read_with_keys(image, [keys]) is None and count_written_entries(image) > 0:
        raise ProvisioningError(
            f"{source.description}: the given keys decrypt none of its entries (wrong keys "
            "file, or the partition is not encrypted)"
        )
    return Source(f"{source.description}, decrypted with the given keys",
                  decrypt_partition(image, keys))


def looks_encrypted(image: bytes) -> bool:
    """Entries are marked written, but none of them reads as plain NVS."""
    return count_written_entries(image) > 0 and plain_layout(image) is None


def render_clear(summary: dict[str, Any], description: str) -> str:
    lines = [
        f"{description}",
        "  encrypted NVS (XTS-AES): namespaces, keys and values need the key material; give "
        "--nvs-keys FILE (the NAME-nvs-keys.bin provision-keys wrote) or --hmac-key-file FILE "
        "(the NAME-hmac-key.bin of --scheme hmac)",
        f"  in the clear: {summary['entries_written']} entries written",
    ]
    for page in summary["pages"]:
        extra = (f", seq {page['seq']}, {page['entries_written']} entries written"
                 if "seq" in page else "")
        lines.append(f"  page {page['page']}: {page['state']}{extra}")
    return "\n".join(lines)


def looks_like_port(target: str) -> bool:
    return bool(_PORT_RE.match(target))


def partition_from_file_bytes(data: bytes, name: str) -> Source:
    """A bare NVS partition image, or a whole-flash dump with a partition table at 0x8000."""
    if len(data) >= PARTITION_TABLE_OFFSET + PARTITION_TABLE_MAX_LEN:
        end = PARTITION_TABLE_OFFSET + PARTITION_TABLE_MAX_LEN
        table_bytes = data[PARTITION_TABLE_OFFSET:end]
        try:
            part = PartitionTable.from_binary(table_bytes, f"{name} at 0x8000").find(
                "data", "nvs", "nvs"
            )
        except PartitionError:
            part = None
        if part is not None:
            keys_part = any(p.type_name == "data" and p.subtype_name == "nvs_keys"
                            for p in PartitionTable.from_binary(table_bytes))
            if part.end > len(data):
                raise ProvisioningError(
                    f"{name}: the nvs partition ends at {part.end:#x}, past the end of the file"
                )
            return Source(
                f"{name} (nvs partition at {part.offset:#x}, {part.size:#x} bytes)",
                data[part.offset : part.end],
                keys_part,
            )
    if not data or len(data) % PAGE_SIZE:
        raise ProvisioningError(
            f"{name} is {len(data)} bytes: an NVS image is a whole number of 4096-byte pages "
            "(or a flash dump with a partition table at 0x8000)"
        )
    return Source(f"{name} ({len(data):#x}-byte NVS image)", data)


def load_file(path: Path) -> Source:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ProvisioningError(f"cannot read {path}: {exc.strerror or exc}") from None
    return partition_from_file_bytes(data, str(path))


def value_json(ns: str, key: str, item: NvsValue, show_secrets: bool) -> dict[str, Any]:
    out: dict[str, Any] = {"type": item.type}
    if not show_secrets and is_secret(ns, key):
        out.update({"value": None, "redacted": True})
        if isinstance(item.value, bytes):
            # A key's length is public (it is in the docs); a password's is not said.
            out["length"] = len(item.value)
    elif isinstance(item.value, bytes):
        out["value"] = item.value.hex()
    else:
        out["value"] = item.value
    return out


def layout_json(layout: Layout, show_secrets: bool = False) -> dict[str, dict[str, Any]]:
    return {
        ns: {key: value_json(ns, key, item, show_secrets) for key, item in keys.items()}
        for ns, keys in layout.items()
    }


def render_json(layout: Layout, show_secrets: bool = False) -> str:
    return json.dumps(layout_json(layout, show_secrets), indent=2, ensure_ascii=False)


def render_text(layout: Layout, description: str, show_secrets: bool = False) -> str:
    lines = [description]
    if not layout:
        lines.append("  (empty: no namespace holds any key)")
    width = max((len(ns) + 1 + len(k) for ns, keys in layout.items() for k in keys), default=0)
    for ns, keys in layout.items():
        for key, item in keys.items():
            name = f"{ns}/{key}".ljust(width)
            if not show_secrets and is_secret(ns, key):
                if isinstance(item.value, bytes):
                    shown = f"<redacted, {len(item.value)} bytes>"
                else:
                    shown = "<redacted>"
            elif isinstance(item.value, bytes):
                shown = item.value.hex()
            elif isinstance(item.value, str):
                shown = json.dumps(item.value, ensure_ascii=False)
            else:
                shown = str(item.value)
            lines.append(f"  {name}  {item.type:<6}  {shown}")
    if not show_secrets:
        lines.append("  (secrets redacted; add --show-secrets to print them)")
    return "\n".join(lines)


def inspect_bytes(source: Source) -> Layout:
    if source.partition_image == b"\xff" * len(source.partition_image):
        return {}
    try:
        return read_layout(source.partition_image)
    except ImageBuildError as exc:
        raise ProvisioningError(f"{source.description}: {exc}") from None
