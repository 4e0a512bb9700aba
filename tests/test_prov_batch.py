"""provision-keys batch against in-memory boards: failures stay with their board, keys are
unique across the batch, a re-run finishes only what failed, the ledger gets a record each."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_prov_flow import FakeBoard

from provisioning import ledger
from provisioning.batch import BatchRequest, Row, UniqueKeys, expand_ports, run_batch
from provisioning.errors import BoardError, ValidationError
from provisioning.flasher import Board
from provisioning.flow import ProvisionRequest, SilentReporter
from provisioning.identity import MacAddress


class MacBoard(FakeBoard):
    def __init__(self, mac: str) -> None:
        super().__init__()
        self._mac = MacAddress.parse(mac)

    @property
    def mac(self) -> MacAddress:
        return self._mac


class Bench:
    """Boards by port; a port named ``wrong-chip`` refuses the connection like esptool."""

    def __init__(self, n: int) -> None:
        self.boards = {f"p{i}": MacBoard(f"AA:BB:CC:00:00:{i:02X}") for i in range(n)}

    @contextlib.contextmanager
    def open(self, port: str) -> Iterator[Board]:
        if port not in self.boards:
            raise BoardError(f"cannot connect to an ESP32-S3 ROM loader on {port}")
        yield self.boards[port]


def batch(tmp_path: Path, ports: list[str], **kw: object) -> BatchRequest:
    return BatchRequest(
        ports=tuple(ports),
        template=ProvisionRequest(operator_names=("alice",)),
        credentials_dir=tmp_path / "creds",
        ledger=tmp_path / "ledger.jsonl",
        **kw,  # type: ignore[arg-type]
    )


def go(bench: Bench, request: BatchRequest, keys: UniqueKeys | None = None) -> dict[str, Row]:
    rows = run_batch(request, bench.open, lambda _p: SilentReporter(), keys)
    assert [r.port for r in rows] == list(request.ports)
    return {r.port: r for r in rows}


def test_one_dead_board_leaves_the_others_done_and_a_rerun_finishes_it(tmp_path: Path) -> None:
    bench = Bench(4)
    bench.boards["p2"].fail_write_after = 5000  # unplugged mid-write
    ports = ["p0", "p1", "p2", "p3", "wrong-chip"]
    rows = go(bench, batch(tmp_path, ports))
    assert [rows[p].ok for p in ports] == [True, True, False, True, False]
    assert rows["p2"].result == "FAILED mid-write"
    assert "re-run the same command" in rows["p2"].advice
    assert rows["wrong-chip"].result == "FAILED" and "ESP32-S3" in rows["wrong-chip"].advice
    creds = tmp_path / "creds"
    assert creds.stat().st_mode & 0o777 == 0o700
    files = sorted(p.name for p in creds.iterdir() if not p.name.startswith("."))
    assert files == [f"robot-AABBCC00000{i}.json" for i in (0, 1, 3)]
    assert all((creds / f).stat().st_mode & 0o777 == 0o600 for f in files)
    assert ledger.verify(tmp_path / "ledger.jsonl").records == 3

    bench.boards["p2"].fail_write_after = None
    rows = go(bench, batch(tmp_path, ports[:4]))
    assert {p: rows[p].result for p in ports[:4]} == {
        "p0": "already done", "p1": "already done", "p2": "provisioned, verified",
        "p3": "already done",
    }  # fmt: skip
    verdict = ledger.verify(tmp_path / "ledger.jsonl")
    assert verdict.ok and verdict.records == 4
    held = json.loads((creds / "robot-AABBCC000002.json").read_text())
    assert held["mac"] == "AA:BB:CC:00:00:02"


def test_a_provisioned_board_without_its_credentials_is_refused_until_rotate(
    tmp_path: Path,
) -> None:
    bench = Bench(2)
    go(bench, batch(tmp_path, ["p0", "p1"]))
    (tmp_path / "creds" / "robot-AABBCC000000.json").unlink()
    before = bench.boards["p0"].nvs()
    rows = go(bench, batch(tmp_path, ["p0", "p1"]))
    assert rows["p0"].result == "refused: already provisioned" and "--rotate" in rows["p0"].advice
    assert bench.boards["p0"].nvs() == before  # nothing written
    assert rows["p1"].result == "already done"
    rotate = BatchRequest(
        ports=("p0", "p1"), template=ProvisionRequest(rotate=True),
        credentials_dir=tmp_path / "creds", ledger=tmp_path / "ledger.jsonl",
    )  # fmt: skip
    rows = go(bench, rotate)
    assert all(r.result == "rotated, verified" for r in rows.values())
    actions = [d["action"] for d in ledger.read_records(tmp_path / "ledger.jsonl")]
    assert actions == ["provision", "provision", "rotate", "rotate"]


def test_no_two_boards_get_the_same_key_even_from_a_repeating_source(tmp_path: Path) -> None:
    draws = iter([b"\x01" * 32, b"\x01" * 32, b"\x02" * 32, b"\x01" * 32, b"\x03" * 32,
                  b"\x04" * 32, b"\x04" * 32, b"\x05" * 32])  # fmt: skip
    keys = UniqueKeys(lambda n: next(draws))
    bench = Bench(2)
    rows = go(bench, batch(tmp_path, ["p0", "p1"]), keys)
    assert all(r.ok for r in rows.values())
    handed = [
        e["key"]
        for f in sorted((tmp_path / "creds").glob("*.json"))
        for e in json.loads(f.read_text())["identities"]
    ]
    assert len(handed) == 4 and len(set(handed)) == 4
    assert keys.repeats == 2


def test_ports_from_globs_in_order_each_once(tmp_path: Path) -> None:
    for name in ("ttyUSB1", "ttyUSB0", "ttyACM0"):
        (tmp_path / name).touch()
    ports = expand_ports([str(tmp_path / "ttyUSB*"), "socket://127.0.0.1:1",
                          str(tmp_path / "ttyUSB0")])  # fmt: skip
    assert ports == [str(tmp_path / "ttyUSB0"), str(tmp_path / "ttyUSB1"), "socket://127.0.0.1:1"]
    with pytest.raises(ValidationError, match="matches no device"):
        expand_ports([str(tmp_path / "ttyXYZ*")])


def test_a_credentials_dir_open_to_others_is_refused(tmp_path: Path) -> None:
    (tmp_path / "creds").mkdir(mode=0o755)
    (tmp_path / "creds").chmod(0o755)
    with pytest.raises(ValidationError, match="open to other users"):
        run_batch(batch(tmp_path, ["p0"]), Bench(1).open, lambda _p: SilentReporter())


def test_a_ledger_that_cannot_be_written_is_said_per_board(tmp_path: Path) -> None:
    (tmp_path / "ledger.jsonl").mkdir()  # a folder where the ledger file should be
    rows = go(Bench(1), batch(tmp_path, ["p0"]))
    assert rows["p0"].result == "provisioned, NOT in the ledger"
    assert "add its record by hand" in rows["p0"].advice
