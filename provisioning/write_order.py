"""The order provisioning writes an NVS partition in, so that a power cut at any byte never
boots a half-old, half-new key store as provisioned.

esptool's flasher stub erases sector by sector just ahead of what it writes, so during a
write the partition is the new image up to some byte, erased flash, then the old image; NVS
reads every surviving old page (with a higher sequence number than the new ones, so old
copies of a key even win). The firmware trusts a store only when ``security/commit`` matches
its keys (firmware_ref/nvs/commit.py); these writes make sure that a matching record exists
only for a complete store:

1. erase every sector of the board's current partition that holds a commit record: from the
   first erase on, the old store no longer verifies (it boots "provisioning interrupted");
2. write the whole new partition with the sector(s) of the new commit record left erased:
   every old page is overwritten, and without its record the new store does not verify yet;
3. write the commit record's sector(s): only now can the store verify, and it is complete.

Pure: bytes in, (offset, bytes) writes out; knows nothing of boards or esptool.
"""

from __future__ import annotations

from firmware_ref.nvs.commit import COMMIT_KEY

SECTOR = 4096
_ENTRIES_START = 64  # page header 32 bytes + entry state bitmap 32 bytes
_ENTRY = 32
_KEY = slice(8, 24)
_COMMIT_KEY_FIELD = COMMIT_KEY.encode().ljust(16, b"\x00")


def commit_sectors(image: bytes) -> list[int]:
    """Indices of the sectors with an entry keyed ``commit``. Raw bytes, not parsed, so a
    damaged or half-written old store is covered too; a payload that happens to look like
    such an entry only adds a sector to erase first or write last, which is harmless."""
    found = []
    for sector in range(len(image) // SECTOR):
        page = image[sector * SECTOR : (sector + 1) * SECTOR]
        for at in range(_ENTRIES_START, SECTOR, _ENTRY):
            if page[at : at + _ENTRY][_KEY] == _COMMIT_KEY_FIELD:
                found.append(sector)
                break
    return found


def write_plan(
    current: bytes,
    image: bytes,
    image_plain: bytes | None = None,
    current_plain: bytes | None = None,
    current_unknown: bool = False,
) -> list[tuple[int, bytes]]:
    """The writes (offset in the partition, data) that turn ``current`` into ``image``.

    Encrypted NVS: the commit record is found in the plaintext (``image_plain``,
    ``current_plain``); the writes carry the ciphertext. ``current_unknown`` (a store this
    host cannot decrypt): every written sector of it is erased first, as any may hold its
    commit record.
    """
    if len(current) != len(image) or len(image) % SECTOR:
        raise ValueError("the current partition and the image must be whole sectors, same size")
    last = commit_sectors(image if image_plain is None else image_plain)
    if not last:
        raise ValueError("the image has no commit record: build it with provisioning.image")
    blank = b"\xff" * SECTOR
    old = (
        range(len(current) // SECTOR)
        if current_unknown
        else commit_sectors(current if current_plain is None else current_plain)
    )
    writes = [
        (sector * SECTOR, blank)
        for sector in old
        if current[sector * SECTOR : (sector + 1) * SECTOR] != blank
    ]
    body = bytearray(image)
    for sector in last:
        body[sector * SECTOR : (sector + 1) * SECTOR] = blank
    writes.append((0, bytes(body)))
    writes += [(sector * SECTOR, image[sector * SECTOR : (sector + 1) * SECTOR]) for sector in last]
    return writes
