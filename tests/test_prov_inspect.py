"""inspect's JSON contract on images made by Espressif's generator: every type, value for value."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from provisioning.cli import main

LONG_BLOB = bytes((i * 7 + 3) % 256 for i in range(10_000))  # spans three pages
FILE_BLOB = bytes(range(256)) * 3


def generator_image(tmp_path: Path, rows: list[tuple[str, str, str, str]], size: str) -> Path:
    lines = ["key,type,encoding,value"] + [",".join(r) for r in rows]
    (tmp_path / "in.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    subprocess.run(
        [sys.executable, "-m", "esp_idf_nvs_partition_gen", "generate",
         str(tmp_path / "in.csv"), str(tmp_path / "out.bin"), size],
        check=True, capture_output=True, timeout=60, cwd=tmp_path,
    )  # fmt: skip
    return tmp_path / "out.bin"


def inspect_json(capsys: pytest.CaptureFixture[str], *argv: str) -> Any:
    try:
        main(["inspect", *argv, "--json", "--show-secrets"])
    except SystemExit as exc:
        assert not exc.code, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def test_every_type_of_a_generator_image_reads_back(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "blob.bin").write_bytes(FILE_BLOB)
    rows = [
        ("ints", "namespace", "", ""),
        ("u8max", "data", "u8", "255"),
        ("i8min", "data", "i8", "-128"),
        ("u16max", "data", "u16", "65535"),
        ("i16min", "data", "i16", "-32768"),
        ("u32max", "data", "u32", "4294967295"),
        ("i32min", "data", "i32", "-2147483648"),
        ("u64max", "data", "u64", "18446744073709551615"),
        ("i64min", "data", "i64", "-9223372036854775808"),
        ("zero", "data", "i32", "0"),
        ("text", "namespace", "", ""),
        ("short", "data", "string", "hello"),
        ("unicode", "data", "string", "café ünïcødé ☃"),
        ("long", "data", "string", "x" * 3000),
        ("blobs", "namespace", "", ""),
        ("hexblob", "data", "hex2bin", "deadbeef00ff"),
        ("b64blob", "data", "base64", base64.b64encode(b"\x00\x01binary\xfe").decode()),
        ("longblob", "data", "hex2bin", LONG_BLOB.hex()),
        ("fileblob", "file", "binary", str(tmp_path / "blob.bin")),
    ]
    for n in range(20):
        rows += [(f"ns{n:02d}", "namespace", "", ""), ("idx", "data", "u8", str(n))]
    doc = inspect_json(capsys, str(generator_image(tmp_path, rows, "0x8000")))
    assert doc["ints"] == {
        "u8max": {"type": "u8", "value": 255},
        "i8min": {"type": "i8", "value": -128},
        "u16max": {"type": "u16", "value": 65535},
        "i16min": {"type": "i16", "value": -32768},
        "u32max": {"type": "u32", "value": 4294967295},
        "i32min": {"type": "i32", "value": -2147483648},
        "u64max": {"type": "u64", "value": 18446744073709551615},
        "i64min": {"type": "i64", "value": -9223372036854775808},
        "zero": {"type": "i32", "value": 0},
    }
    assert doc["text"] == {
        "short": {"type": "string", "value": "hello"},
        "unicode": {"type": "string", "value": "café ünïcødé ☃"},
        "long": {"type": "string", "value": "x" * 3000},
    }
    assert doc["blobs"] == {
        "hexblob": {"type": "blob", "value": "deadbeef00ff"},
        "b64blob": {"type": "blob", "value": b"\x00\x01binary\xfe".hex()},
        "longblob": {"type": "blob", "value": LONG_BLOB.hex()},
        "fileblob": {"type": "blob", "value": FILE_BLOB.hex()},
    }
    for n in range(20):
        assert doc[f"ns{n:02d}"] == {"idx": {"type": "u8", "value": n}}
    assert all(v["value"] == v["value"].lower() for v in doc["blobs"].values())


def test_a_full_partition_reads_back(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rows = [("full", "namespace", "", "")]
    rows += [(f"k{n:03d}", "data", "u32", str(n * 1000)) for n in range(2 * 126 - 1)]
    doc = inspect_json(capsys, str(generator_image(tmp_path, rows, "0x3000")))
    assert len(doc["full"]) == 2 * 126 - 1
    assert doc["full"]["k250"] == {"type": "u32", "value": 250_000}


def test_a_whole_flash_dump_is_inspected_through_its_partition_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from firmware_ref.partitions import DEFAULT_NVS_OFFSET, write_partition_table
    from rig.sim.flash import MemoryFlash

    image = generator_image(tmp_path, [("app", "namespace", "", ""), ("boots", "data", "u16", "7")],
                            "0x6000").read_bytes()  # fmt: skip
    flash = MemoryFlash(2 * 1024 * 1024)
    write_partition_table(flash)
    flash.write(DEFAULT_NVS_OFFSET, image)
    (tmp_path / "flash.bin").write_bytes(flash.snapshot())
    assert inspect_json(capsys, str(tmp_path / "flash.bin")) == {
        "app": {"boots": {"type": "u16", "value": 7}}
    }
