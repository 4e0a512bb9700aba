"""The provisioning ledger: what a record holds (never a secret), the hash chain that shows
edited, removed and reordered records, and appends from many threads that never interleave."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
from test_prov_flow import IDENTITY, MAC, PASSWORD, FakeBoard, full_request

from provisioning import ledger
from provisioning.cli import main
from provisioning.flow import ProvisionRequest, ledger_entry, provision_board
from provisioning.image import read_layout


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    try:
        main(list(argv))
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def _three_runs(tmp_path: Path) -> tuple[Path, list[bytes]]:
    """Provision, rotate, re-provision one board; a record each. Returns the keys used."""
    path = tmp_path / "ledger.jsonl"
    board = FakeBoard()
    keys: list[bytes] = []
    for request in (
        full_request(tmp_path, credentials_out=tmp_path / "a.json"),
        ProvisionRequest(rotate=True, credentials_out=tmp_path / "b.json"),
        full_request(tmp_path, credentials_out=tmp_path / "c.json"),
    ):
        result = provision_board(board, request)
        keys.extend(e.key for e in result.credentials.identities)
        ledger.append(path, ledger_entry(result, request))
    keys.extend(read_layout(board.nvs())["operators"][k].value  # type: ignore[misc]
                for k in ("key0", "key1"))
    return path, keys


def test_records_name_fingerprints_and_what_they_replaced_never_a_secret(tmp_path: Path) -> None:
    path, keys = _three_runs(tmp_path)
    text = path.read_text()
    for key in keys:
        assert key.hex() not in text and key.hex().upper() not in text
    assert PASSWORD not in text
    docs = [json.loads(line) for line in text.splitlines()]
    assert [d["action"] for d in docs] == ["provision", "rotate", "reprovision"]
    assert [d["seq"] for d in docs] == [1, 2, 3]
    first, rotated, again = docs
    assert first["mac"] == str(MAC) and first["identity"] == IDENTITY
    assert first["wifi_ssid"] == "Lab" and first["speed_lim_mm_s"] == 750
    assert first["operators"] == ["op-alice", "op-bob"]
    assert first["verify"] == "passed" and first["encrypted"] is False
    assert first["replaces"] == {"keys": [], "record": None}
    robot_fp = next(k["sha256"] for k in first["keys"] if k["role"] == "robot")
    assert robot_fp == ledger.fingerprint(keys[0])
    # the rotation names the robot key it replaced and the record that put it there
    assert {"identity": IDENTITY, "sha256": robot_fp} in rotated["replaces"]["keys"]
    assert rotated["replaces"]["record"] == first["hash"]
    assert again["replaces"]["record"] == rotated["hash"]
    assert again["prev"] == rotated["hash"] and first["prev"] == ledger.GENESIS
    assert ledger.verify(path).ok
    assert path.stat().st_mode & 0o777 == 0o600


def _lines(path: Path) -> list[bytes]:
    return path.read_bytes().splitlines(keepends=True)


@pytest.mark.parametrize("line", [0, 1, 2])
def test_one_changed_byte_in_any_record_is_reported(tmp_path: Path, line: int) -> None:
    path, _ = _three_runs(tmp_path)
    lines = _lines(path)
    doc = json.loads(lines[line])
    # one byte of the MAC (a value, so the line stays valid JSON and only the hash tells)
    old = doc["mac"].encode()
    new = old[:-1] + (b"0" if old[-1:] != b"0" else b"1")
    lines[line] = lines[line].replace(old, new, 1)
    path.write_bytes(b"".join(lines))
    verdict = ledger.verify(path)
    assert not verdict.ok
    assert any(p.line == line + 1 and "edited" in p.message for p in verdict.problems)


def test_removed_and_reordered_records_are_reported(tmp_path: Path) -> None:
    path, _ = _three_runs(tmp_path)
    lines = _lines(path)
    path.write_bytes(lines[0] + lines[2])
    problems = ledger.verify(path).problems
    assert any(p.line == 2 and "prev hash" in p.message for p in problems)
    path.write_bytes(lines[1] + lines[0] + lines[2])
    problems = ledger.verify(path).problems
    assert {p.line for p in problems} >= {1, 2, 3}
    assert any("sequence" in p.message for p in problems)


def test_a_cut_off_tail_shows_only_against_the_noted_head(tmp_path: Path) -> None:
    path, _ = _three_runs(tmp_path)
    head = ledger.verify(path).head
    path.write_bytes(b"".join(_lines(path)[:2]))
    assert ledger.verify(path).ok  # the chain alone cannot tell a shorter ledger
    assert not ledger.verify(path, head).ok


def test_appends_from_many_threads_chain_one_after_another(tmp_path: Path) -> None:
    path, _ = _three_runs(tmp_path)
    template = ledger.Entry(
        action="provision", mac="AA:BB:CC:00:00:00", identity="robot-x", keys=(),
        operators=(), wifi_ssid=None, speed_lim_mm_s=None, encrypted=False,
        verify="passed", image_sha256="0" * 64,
    )  # fmt: skip

    def worker(n: int) -> None:
        for i in range(15):
            mac = f"AA:BB:CC:00:{n:02X}:{i:02X}"
            ledger.append(path, ledger.Entry(**{**template.__dict__, "mac": mac}))

    threads = [threading.Thread(target=worker, args=(n,)) for n in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    verdict = ledger.verify(path)
    assert verdict.ok, verdict.problems
    assert verdict.records == 3 + 6 * 15


def test_cli_dry_run_records_and_ledger_verify_and_show(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "l.jsonl"
    for n in range(2):
        code, out, err = run(
            capsys, "--dry-run", "--mac", str(MAC), "--image-out", str(tmp_path / f"{n}.bin"),
            "--credentials-out", str(tmp_path / f"{n}.json"), "--wifi-ssid", "Lab",
            "--wifi-password", PASSWORD, "--ledger", str(path),
        )  # fmt: skip
        assert code == 0, err
        assert f"ledger: record {n + 1}" in out
    assert PASSWORD not in path.read_text()
    code, out, err = run(capsys, "ledger", "verify", str(path))
    assert code == 0, err
    assert "2 records, chain intact" in out
    code, out, err = run(capsys, "ledger", "show", str(path))
    assert code == 0, err
    assert IDENTITY in out and "offline" in out
    data = bytearray(path.read_bytes())
    at = data.index(b'"Lab"') + 1
    data[at] ^= 0x20  # "Lab" -> "lab"
    path.write_bytes(bytes(data))
    code, out, err = run(capsys, "ledger", "verify", str(path))
    assert code == 1
    assert "line 1: edited" in err
