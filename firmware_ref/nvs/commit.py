"""The provisioning commit record: which stored keys make up one complete provisioning.

``security/commit`` holds ``v1:<sha256 hex>`` over every key of the namespaces that decide
who may connect and who may drive (``security`` without the record itself, ``operators``):
names, types and values, in a canonical order. ``provision-keys`` writes it as the image's
last item, and in a flash write of its own after the rest of the partition (docs/nvs-layout.md,
"Provisioning commit"); the firmware checks it at boot. A store whose keys do not match it (a
write cut by a power loss: part old image, part new) boots as "provisioning interrupted",
unprovisioned. The firmware never writes these namespaces, so the record stays valid for the
life of a provisioning; speed limit, relay latch and Wi-Fi change at run time and are not in it.
Pure: no flash, no NVS; both the firmware and provisioning call it with their own view.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

COMMIT_NAMESPACE = "security"
COMMIT_KEY = "commit"
COMMITTED_NAMESPACES = ("security", "operators")
COMMIT_PREFIX = "v1:"
_DOMAIN = b"esp32-robot provisioning commit v1\x00"

CommitEntry = tuple[str, str, str, int | str | bytes]
"""(namespace, key, type name as NVS lists it: u8 .. string, blob; value)."""


def is_committed_key(namespace: str, key: str) -> bool:
    """Whether ``namespace/key`` is covered by the record (the record itself is not)."""
    return namespace in COMMITTED_NAMESPACES and (namespace, key) != (
        COMMIT_NAMESPACE,
        COMMIT_KEY,
    )


def _field(data: bytes) -> bytes:
    return len(data).to_bytes(4, "little") + data


def commit_value(entries: Iterable[CommitEntry]) -> str:
    """The record for ``entries`` (keys outside the committed namespaces are ignored)."""
    h = hashlib.sha256(_DOMAIN)
    covered = sorted(
        (ns, key, type_name, value)
        for ns, key, type_name, value in entries
        if is_committed_key(ns, key)
    )
    for ns, key, type_name, value in covered:
        if isinstance(value, bytes):
            raw = value
        elif isinstance(value, str):
            raw = value.encode("utf-8", "surrogatepass")
        else:
            raw = str(value).encode("ascii")
        for part in (ns.encode(), key.encode(), type_name.encode(), raw):
            h.update(_field(part))
    return COMMIT_PREFIX + h.hexdigest()
