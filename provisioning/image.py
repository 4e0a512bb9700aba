"""Builds the complete NVS partition image a board is provisioned with, before any flash write.

Settings -> the generator's CSV -> Espressif's ``esp_idf_nvs_partition_gen`` -> bytes, then the
bytes are read back with ``firmware_ref.nvs`` and compared value for value. Knows nothing of
ports or esptool. The CSV never touches the disk (it holds the keys): it is fed to the
generator's own CSV-row entry point in memory, which is exactly what its ``generate`` command
does per row.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Literal, cast

from esp_idf_nvs_partition_gen import nvs_partition_gen as nvs_gen

from firmware_ref.nvs.commit import COMMIT_KEY, commit_value
from firmware_ref.nvs.encrypted import NvsSecurityKeys, decrypt_partition
from firmware_ref.settings import PskIdentity
from provisioning._nvs_adapter import read_entries
from provisioning.errors import ImageBuildError

NvsType = Literal["u8", "i8", "u16", "i16", "u32", "i32", "u64", "i64", "string", "blob"]
INT_TYPES: dict[str, tuple[int, int]] = {
    "u8": (0, 0xFF),
    "i8": (-0x80, 0x7F),
    "u16": (0, 0xFFFF),
    "i16": (-0x8000, 0x7FFF),
    "u32": (0, 0xFFFF_FFFF),
    "i32": (-0x8000_0000, 0x7FFF_FFFF),
    "u64": (0, 0xFFFF_FFFF_FFFF_FFFF),
    "i64": (-0x8000_0000_0000_0000, 0x7FFF_FFFF_FFFF_FFFF),
}
PAGE_SIZE = 4096
MIN_PARTITION_SIZE = 3 * PAGE_SIZE  # the generator's minimum for a writable NVS
KEY_MAX_CHARS = 15

# The namespaces and keys of firmware_ref/settings.py; listed once so inspect can redact them.
NS_SECURITY = "security"
NS_OPERATORS = "operators"
NS_SAFETY = "safety"
NS_WIFI = "wifi"
SECRET_KEYS: frozenset[tuple[str, str]] = frozenset(
    {(NS_SECURITY, "dtls_psk"), (NS_WIFI, "password")}
)


def is_secret(namespace: str, key: str) -> bool:
    """PSK blobs (the robot's and every operator's ``key<N>``) and the Wi-Fi password."""
    if (namespace, key) in SECRET_KEYS:
        return True
    return namespace == NS_OPERATORS and key.startswith("key") and key[3:].isdigit()


@dataclass(frozen=True)
class NvsValue:
    """One typed NVS value; the value stays out of reprs because it may be a key."""

    type: NvsType
    value: int | str | bytes = field(repr=False)

    def __post_init__(self) -> None:
        if self.type in INT_TYPES:
            lo, hi = INT_TYPES[self.type]
            if not isinstance(self.value, int) or isinstance(self.value, bool):
                raise ImageBuildError(f"an NVS {self.type} holds an integer")
            if not lo <= self.value <= hi:
                raise ImageBuildError(f"{self.value} does not fit an NVS {self.type}")
        elif self.type == "string":
            if not isinstance(self.value, str):
                raise ImageBuildError("an NVS string holds text")
            if "\x00" in self.value:
                raise ImageBuildError("an NVS string cannot hold a NUL character")
        elif self.type == "blob" and not isinstance(self.value, bytes):
            raise ImageBuildError("an NVS blob holds bytes")


Layout = dict[str, dict[str, NvsValue]]
"""namespace -> key -> typed value, in the order they are written."""


@dataclass(frozen=True)
class ProvisioningPlan:
    """Everything one board gets; turned into the settings.py NVS layout by :meth:`layout`."""

    robot: PskIdentity
    operators: tuple[PskIdentity, ...] = ()
    speed_lim_mm_s: int | None = None
    wifi_ssid: str | None = None
    wifi_password: str | None = field(default=None, repr=False)
    relay_faults: int | None = None
    relay_latch: int | None = None

    @property
    def allowlist(self) -> tuple[str, ...] | None:
        # PROV-OPS: the allow-list names exactly the provisioned operators; none -> absent.
        return tuple(op.identity for op in self.operators) or None

    def layout(self) -> Layout:
        # Written in this order on purpose: the robot key and then the commit record go
        # last, so an image cut short while flashing never looks like a complete store.
        out: Layout = {}
        safety: dict[str, NvsValue] = {}
        if self.speed_lim_mm_s is not None:
            safety["speed_lim"] = NvsValue("u32", self.speed_lim_mm_s)
        if self.relay_faults is not None:
            safety["relay_faults"] = NvsValue("u8", self.relay_faults)
        if self.relay_latch is not None:
            safety["relay_latch"] = NvsValue("u8", self.relay_latch)
        if safety:
            out[NS_SAFETY] = safety
        if self.wifi_ssid is not None and self.wifi_password is not None:
            out[NS_WIFI] = {
                "ssid": NvsValue("string", self.wifi_ssid),
                "password": NvsValue("string", self.wifi_password),
            }
        if self.operators:
            ops: dict[str, NvsValue] = {"count": NvsValue("u8", len(self.operators))}
            for n, op in enumerate(self.operators):
                ops[f"id{n}"] = NvsValue("string", op.identity)
                ops[f"key{n}"] = NvsValue("blob", op.key)
            allow = self.allowlist
            assert allow is not None
            ops["allowlist"] = NvsValue("string", "\n".join(allow))
            out[NS_OPERATORS] = ops
        out[NS_SECURITY] = {
            "dtls_id": NvsValue("string", self.robot.identity),
            "dtls_psk": NvsValue("blob", self.robot.key),
        }
        return with_commit(out)


def with_commit(layout: Layout) -> Layout:
    """``layout`` with its ``security/commit`` record (re)computed and placed last: the
    last item of the image, after every key it covers (firmware_ref/nvs/commit.py)."""
    out: Layout = {ns: dict(keys) for ns, keys in layout.items() if ns != NS_SECURITY}
    security = {k: v for k, v in layout.get(NS_SECURITY, {}).items() if k != COMMIT_KEY}
    entries = [
        (ns, key, item.type, item.value)
        for ns, keys in {**out, NS_SECURITY: security}.items()
        for key, item in keys.items()
    ]
    security[COMMIT_KEY] = NvsValue("string", commit_value(entries))
    out[NS_SECURITY] = security
    return out


def _csv_rows(layout: Mapping[str, Mapping[str, NvsValue]]) -> Iterator[tuple[str, str, str, str]]:
    for namespace, entries in layout.items():
        _check_key(namespace)
        yield namespace, "namespace", "", ""
        for key, item in entries.items():
            _check_key(key)
            if item.type == "blob":
                assert isinstance(item.value, bytes)
                yield key, "data", "hex2bin", item.value.hex()
            else:
                if isinstance(item.value, str) and "\n#" in item.value:
                    # The generator's CSV reader drops every line starting with '#', even
                    # inside a quoted value: such a string would be silently cut.
                    raise ImageBuildError(
                        f"{namespace}/{key} has a line starting with '#': the NVS generator "
                        "cannot store it; change the value"
                    )
                yield key, "data", item.type, str(item.value)


def _check_key(key: str) -> None:
    if not key or len(key) > KEY_MAX_CHARS:
        raise ImageBuildError(f"NVS key {key!r} must have 1 to {KEY_MAX_CHARS} characters")


def render_csv(layout: Mapping[str, Mapping[str, NvsValue]]) -> str:
    """The generator's input (header ``key,type,encoding,value``); holds secrets in clear."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(("key", "type", "encoding", "value"))
    for row in _csv_rows(layout):
        writer.writerow(row)
    return buf.getvalue()


def check_partition_size(size: int) -> None:
    if size % PAGE_SIZE or size < MIN_PARTITION_SIZE:
        raise ImageBuildError(
            f"the nvs partition is {size:#x} bytes: it must be a multiple of 0x1000 and at "
            f"least {MIN_PARTITION_SIZE:#x}; fix the board's partition table"
        )


def generate_image(csv_text: str, size: int, xts_key: bytes | None = None) -> bytes:
    """Run Espressif's generator over ``csv_text`` for a ``size``-byte partition (version 2).

    Reads the CSV as the generator's ``generate`` command does (``#`` lines skipped,
    ``csv.DictReader``) and hands each row to its ``write_entry``.
    """
    check_partition_size(size)
    out = io.BytesIO()
    reader = csv.DictReader(
        (line for line in io.StringIO(csv_text) if line[:1] != "#"), delimiter=","
    )
    try:
        # The generator keeps its last page free for NVS's own relocation, like `generate`.
        # xts_key (eky + tky, 64 bytes): the generator's own encrypt mode, entries in XTS-AES
        with nvs_gen.nvs_open(out, size - PAGE_SIZE, nvs_gen.Page.VERSION2,
                              is_encrypt=xts_key is not None, key=xts_key) as nvs:
            for row in reader:
                if len(row["key"]) > KEY_MAX_CHARS:
                    raise ImageBuildError(f"NVS key {row['key']!r} is longer than 15 characters")
                nvs_gen.write_entry(nvs, row["key"], row["type"], row["encoding"], row["value"])
    except (nvs_gen.InsufficientSizeError, nvs_gen.PageFullError):
        raise ImageBuildError(
            f"the settings do not fit the {size:#x}-byte nvs partition: provision fewer "
            "operators or enlarge the partition"
        ) from None
    except nvs_gen.InputError as exc:
        # The generator's messages name the key and the problem, not the value.
        raise ImageBuildError(f"Espressif's NVS generator refused the settings: {exc}") from None
    image = out.getvalue()
    if len(image) != size:
        raise ImageBuildError(
            f"the generator made {len(image)} bytes for a {size:#x}-byte partition: "
            "report this as a bug"
        )
    return image


def read_layout(partition_image: bytes) -> Layout:
    """Every namespace and key of an NVS partition image, read with ``firmware_ref.nvs``."""
    layout: Layout = {}
    for namespace, key, type_name, value in read_entries(partition_image):
        layout.setdefault(namespace, {})[key] = NvsValue(cast("NvsType", type_name), value)
    return layout


def _same(a: NvsValue, b: NvsValue) -> bool:
    return a.type == b.type and a.value == b.value


def compare_layouts(want: Layout, got: Layout) -> list[str]:
    """Differences between two stores as ``namespace/key: what`` lines, values never shown."""
    problems: list[str] = []
    for ns, keys in want.items():
        for key, item in keys.items():
            seen = got.get(ns, {}).get(key)
            if seen is None:
                problems.append(f"{ns}/{key}: missing")
            elif seen.type != item.type:
                problems.append(f"{ns}/{key}: type {seen.type}, expected {item.type}")
            elif not _same(seen, item):
                problems.append(f"{ns}/{key}: value differs")
    for ns, keys in got.items():
        for key in keys:
            if key not in want.get(ns, {}):
                problems.append(f"{ns}/{key}: not expected")
    return problems


def build_image(layout: Layout, size: int, keys: NvsSecurityKeys | None = None) -> bytes:
    """The complete partition image for ``layout``, proven to read back value for value.

    With ``keys`` the generator runs in its encrypt mode, and the read-back decrypts the
    image the way the firmware's nvs_flash does before comparing.
    """
    image = generate_image(render_csv(layout), size, None if keys is None else keys.xts_key)
    plain = image if keys is None else decrypt_partition(image, keys)
    problems = compare_layouts(layout, read_layout(plain))
    if problems:
        raise ImageBuildError(
            "the generated NVS image does not read back as intended ("
            + "; ".join(problems[:5])
            + "): report this as a bug"
        )
    return image
