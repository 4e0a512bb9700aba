"""The provisioning run against an in-memory board: what it writes, what a failure leaves."""

from __future__ import annotations

import hashlib
import json
import stat
from collections.abc import Callable
from pathlib import Path

import pytest

from firmware_ref.nvs import Nvs
from firmware_ref.nvs.settings_store import NvsSettingsStore
from firmware_ref.partitions import (
    DEFAULT_NVS_OFFSET,
    DEFAULT_NVS_SIZE,
    DEFAULT_PARTITION_TABLE,
    PARTITION_TABLE_OFFSET,
    Partition,
    PartitionTable,
    write_partition_table,
)
from provisioning.credentials import load_credentials
from provisioning.errors import BoardError, BoardState, ValidationError
from provisioning.flasher import ProgressFn
from provisioning.flow import TABLE_FIRST_READ, ProvisionRequest, dry_run, provision_board
from provisioning.identity import MacAddress
from provisioning.image import NvsValue, read_layout
from rig.sim.flash import MemoryFlash

MAC = MacAddress.parse("AA:BB:CC:DD:EE:FE")
IDENTITY = "robot-AABBCCDDEEFE"
PASSWORD = "correct horse battery"


class FakeBoard:
    """A board in download mode: flash behind a ROM-loader-like read/write API."""

    def __init__(self, table: PartitionTable | None = DEFAULT_PARTITION_TABLE) -> None:
        self.flash = MemoryFlash(4 * 1024 * 1024)
        if table is not None:
            write_partition_table(self.flash, table)
        self.writes = 0
        self.fail_write_after: int | None = None  # bytes into the write when the link drops
        self.corrupt_writes = 0  # how many writes flip a bit
        self.fail_reads_at: int | None = None  # reads and MD5s at this offset time out
        self.reads: list[tuple[int, int]] = []  # (offset, length) of every read_flash

    @property
    def mac(self) -> MacAddress:
        return MAC

    def read_flash(self, offset: int, length: int, progress: ProgressFn | None = None) -> bytes:
        if self.fail_reads_at is not None and offset == self.fail_reads_at:
            raise OSError("read timed out")
        self.reads.append((offset, length))
        if progress:
            progress(length, length)
        return self.flash.read(offset, length)

    def write_flash(self, offset: int, data: bytes, progress: ProgressFn | None = None) -> None:
        self.writes += 1
        self.flash.erase(offset, (len(data) + 4095) // 4096 * 4096)
        if self.fail_write_after is not None:
            self.flash.write(offset, data[: self.fail_write_after])
            raise OSError("serial link lost")
        payload = bytearray(data)
        if self.corrupt_writes:
            self.corrupt_writes -= 1
            payload[100] ^= 0x01
        for at in range(0, len(payload), 1024):
            self.flash.write(offset + at, bytes(payload[at : at + 1024]))
            if progress:
                progress(min(at + 1024, len(payload)), len(payload))

    def flash_md5(self, offset: int, length: int) -> str:
        if self.fail_reads_at is not None and offset == self.fail_reads_at:
            raise OSError("read timed out")
        return hashlib.md5(self.flash.read(offset, length)).hexdigest()

    def nvs(self) -> bytes:
        return self.flash.read(DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE)


class Recorder:
    def __init__(self) -> None:
        self.steps: list[str] = []
        self.phases: set[str] = set()

    def step(self, message: str) -> None:
        self.steps.append(message)

    def progress(self, phase: str, done: int, total: int) -> None:
        self.phases.add(phase)


def full_request(tmp_path: Path, **kw: object) -> ProvisionRequest:
    args: dict[str, object] = {
        "operator_names": ("alice", "bob"),
        "speed_lim_mm_s": 750,
        "wifi_ssid": "Lab",
        "wifi_password": PASSWORD,
        "credentials_out": tmp_path / "robot.json",
        "host": "10.0.0.7",
    }
    args.update(kw)
    return ProvisionRequest(**args)  # type: ignore[arg-type]


@pytest.mark.req("PROV-PSK")
@pytest.mark.req("PROV-OPS")
@pytest.mark.req("PROV-WIFI")
def test_provision_writes_every_value_and_the_matching_credentials(tmp_path: Path) -> None:
    board = FakeBoard()
    rec = Recorder()
    result = provision_board(board, full_request(tmp_path), rec)
    nvs = read_layout(board.nvs())
    creds = load_credentials(tmp_path / "robot.json")
    keys = creds.psk_store()
    assert nvs["security"]["dtls_id"] == NvsValue("string", IDENTITY)
    assert nvs["security"]["dtls_psk"] == NvsValue("blob", keys[IDENTITY])
    assert len(keys[IDENTITY]) == 32
    assert nvs["operators"]["count"].value == 2
    assert nvs["operators"]["key0"].value == keys["op-alice"]
    assert nvs["operators"]["key1"].value == keys["op-bob"]
    assert nvs["operators"]["allowlist"].value == "op-alice\nop-bob"
    assert nvs["safety"]["speed_lim"] == NvsValue("u32", 750)
    assert nvs["wifi"] == {
        "ssid": NvsValue("string", "Lab"),
        "password": NvsValue("string", PASSWORD),
    }
    assert len(set(keys.values())) == 3  # every identity has its own key
    doc = json.loads((tmp_path / "robot.json").read_text())
    assert doc["host"] == "10.0.0.7" and doc["dtls_port"] == 5684
    assert stat.S_IMODE((tmp_path / "robot.json").stat().st_mode) == 0o600
    assert {"reading", "flashing", "verifying"} <= rec.phases
    assert result.identity == IDENTITY and result.image == board.nvs()


def test_nothing_in_steps_or_result_repr_holds_a_secret(tmp_path: Path) -> None:
    board = FakeBoard()
    rec = Recorder()
    result = provision_board(board, full_request(tmp_path), rec)
    text = "\n".join(rec.steps) + repr(result)
    for key in load_credentials(tmp_path / "robot.json").psk_store().values():
        assert key.hex() not in text
    assert PASSWORD not in text


@pytest.mark.req("SAFE-RELAY")
def test_reprovisioning_keeps_a_latched_relay_fault(tmp_path: Path) -> None:
    board = FakeBoard()
    provision_board(board, full_request(tmp_path))
    # The firmware latched a permanent relay fault since: emulate that with a rotation-style edit.
    from provisioning.image import build_image

    layout = read_layout(board.nvs())
    layout["safety"]["relay_faults"] = NvsValue("u8", 3)
    layout["safety"]["relay_latch"] = NvsValue("u8", 1)
    board.write_flash(DEFAULT_NVS_OFFSET, build_image(layout, DEFAULT_NVS_SIZE))
    provision_board(board, ProvisionRequest())
    after = read_layout(board.nvs())
    assert after["safety"] == {
        "relay_faults": NvsValue("u8", 3),
        "relay_latch": NvsValue("u8", 1),
    }
    assert "wifi" not in after and "operators" not in after  # a fresh provision replaces the rest


@pytest.mark.req("PROV-PSK")
def test_rotate_changes_only_the_robot_key(tmp_path: Path) -> None:
    board = FakeBoard()
    provision_board(board, full_request(tmp_path))
    before = read_layout(board.nvs())
    result = provision_board(
        board, ProvisionRequest(rotate=True, credentials_out=tmp_path / "rotated.json")
    )
    after = read_layout(board.nvs())
    assert after["security"]["dtls_psk"].value != before["security"]["dtls_psk"].value
    changed = ("dtls_psk", "commit")  # the key, and the commit record over the keys
    after_rest = {
        ns: {k: v for k, v in keys.items() if k not in changed} for ns, keys in after.items()
    }
    before_rest = {
        ns: {k: v for k, v in keys.items() if k not in changed} for ns, keys in before.items()
    }
    assert after_rest == before_rest
    assert after["security"]["commit"] != before["security"]["commit"]
    creds = load_credentials(tmp_path / "rotated.json").psk_store()
    assert creds[IDENTITY] == after["security"]["dtls_psk"].value
    assert creds["op-alice"] == before["operators"]["key0"].value  # operators keep their keys
    assert result.rotated and "operators/key0" in result.kept_keys


def test_rotate_refuses_other_settings_and_a_blank_board(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="--rotate changes only the robot key"):
        provision_board(FakeBoard(), ProvisionRequest(rotate=True, speed_lim_mm_s=500))
    board = FakeBoard()
    with pytest.raises(ValidationError, match="found no robot key on the board"):
        provision_board(board, ProvisionRequest(rotate=True))
    assert board.writes == 0


def test_rotate_refuses_a_store_made_for_another_mac(tmp_path: Path) -> None:
    board = FakeBoard()
    dry_run(ProvisionRequest(), MacAddress.parse("02:00:00:00:00:01"), tmp_path / "other.bin")
    board.write_flash(DEFAULT_NVS_OFFSET, (tmp_path / "other.bin").read_bytes())
    board.writes = 0
    with pytest.raises(ValidationError, match="names identity 'robot-020000000001' but its MAC"):
        provision_board(board, ProvisionRequest(rotate=True))
    assert board.writes == 0


# -- failure guarantees -------------------------------------------------------------


def _untouched(board: FakeBoard, run: Callable[[], object]) -> BoardError:
    before = board.flash.snapshot()
    with pytest.raises(BoardError) as info:
        run()
    assert info.value.state is BoardState.UNTOUCHED
    assert "board untouched" in str(info.value)
    assert board.writes == 0 and board.flash.snapshot() == before
    return info.value


def test_blank_flash_without_partition_table_leaves_the_board_untouched(tmp_path: Path) -> None:
    board = FakeBoard(table=None)
    err = _untouched(board, lambda: provision_board(board, full_request(tmp_path)))
    assert "no partition table" in str(err)
    assert not (tmp_path / "robot.json").exists()
    assert list(tmp_path.iterdir()) == []


def test_table_without_nvs_leaves_the_board_untouched(tmp_path: Path) -> None:
    table = PartitionTable((Partition("factory", 0x00, 0x00, 0x10000, 0x100000),))
    board = FakeBoard(table)
    err = _untouched(board, lambda: provision_board(board, full_request(tmp_path)))
    assert "no partition with" in str(err)


def test_settings_too_big_for_the_partition_leave_the_board_untouched(tmp_path: Path) -> None:
    table = PartitionTable(
        (
            Partition("nvs", 0x01, 0x02, 0x9000, 0x3000),
            Partition("factory", 0x00, 0x00, 0x10000, 0x100000),
        )
    )
    board = FakeBoard(table)
    request = full_request(tmp_path, operator_names=tuple(f"op{n}" for n in range(60)))
    err = _untouched(board, lambda: provision_board(board, request))
    assert "do not fit the 0x3000-byte nvs partition" in str(err)


def test_failed_read_leaves_the_board_untouched(tmp_path: Path) -> None:
    board = FakeBoard()
    board.fail_reads_at = DEFAULT_NVS_OFFSET
    _untouched(board, lambda: provision_board(board, full_request(tmp_path)))


def test_existing_credentials_file_is_refused_before_the_board_is_touched(tmp_path: Path) -> None:
    (tmp_path / "robot.json").write_text("{}")
    board = FakeBoard()
    from provisioning.errors import CredentialsFileError

    with pytest.raises(CredentialsFileError, match="already exists"):
        provision_board(board, full_request(tmp_path))
    assert board.writes == 0


def test_link_lost_while_writing_says_partial_and_a_rerun_succeeds(tmp_path: Path) -> None:
    board = FakeBoard()
    board.fail_write_after = 5000
    with pytest.raises(BoardError) as info:
        provision_board(board, full_request(tmp_path))
    assert info.value.state is BoardState.PARTIAL
    assert "may hold a partial image: re-run the same command" in str(info.value)
    assert list(tmp_path.iterdir()) == []  # staged credentials discarded
    board.fail_write_after = None
    provision_board(board, full_request(tmp_path))
    assert read_layout(board.nvs())["security"]["dtls_id"].value == IDENTITY


def test_a_cut_short_image_never_looks_provisioned(tmp_path: Path) -> None:
    """Every cut point of the write: the store reads as not provisioned, or as complete."""
    result = dry_run(full_request(tmp_path), MAC, tmp_path / "nvs.bin")
    full = read_layout(result.image)
    tried = 0
    for cut in range(0, 4096 + 64, 32):
        board = FakeBoard()
        board.fail_write_after = cut
        with pytest.raises(OSError):
            board.write_flash(DEFAULT_NVS_OFFSET, result.image)
        partial = read_layout(board.nvs())
        booted = NvsSettingsStore(Nvs(MemoryFlash(DEFAULT_NVS_SIZE, board.nvs()))).load()
        tried += 1
        if booted.provisioned:
            assert partial == full, f"cut at {cut} bytes left a provisioned-looking store"
        else:
            with pytest.raises(ValidationError, match=r"found no robot key|interrupted"):
                provision_board(board, ProvisionRequest(rotate=True))
    assert tried == 130


def test_one_bad_write_is_retried_and_verified(tmp_path: Path) -> None:
    board = FakeBoard()
    board.corrupt_writes = 2  # the store, then its commit record's sector (written last)
    rec = Recorder()
    provision_board(board, full_request(tmp_path), rec)
    # 2 writes; then the retry also erases the bad store's commit sector first: 3 more
    assert board.writes == 5
    assert any("verify failed" in s and "writing again" in s for s in rec.steps)
    assert (tmp_path / "robot.json").exists()


def test_verify_that_keeps_failing_says_partial(tmp_path: Path) -> None:
    board = FakeBoard()
    board.corrupt_writes = 5
    with pytest.raises(BoardError) as info:
        provision_board(board, full_request(tmp_path))
    assert info.value.state is BoardState.PARTIAL
    assert f"first differing byte at {DEFAULT_NVS_OFFSET + 100:#x}" in str(info.value)
    assert not (tmp_path / "robot.json").exists()


def _nvs_reads(board: FakeBoard) -> list[tuple[int, int]]:
    end = DEFAULT_NVS_OFFSET + DEFAULT_NVS_SIZE
    return [(o, n) for o, n in board.reads if DEFAULT_NVS_OFFSET <= o < end]


def test_a_blank_board_is_provisioned_without_reading_a_byte_of_nvs(tmp_path: Path) -> None:
    board = FakeBoard()
    provision_board(board, full_request(tmp_path))
    # erased pages are known by their MD5, and the write is verified by the board's MD5
    assert _nvs_reads(board) == []
    assert board.reads == [(PARTITION_TABLE_OFFSET, TABLE_FIRST_READ)]  # the table's head only
    assert read_layout(board.nvs())["security"]["dtls_id"] == NvsValue("string", IDENTITY)


def test_only_the_nvs_pages_in_use_are_read(tmp_path: Path) -> None:
    board = FakeBoard()
    provision_board(board, full_request(tmp_path))
    used = [
        at for at in range(0, DEFAULT_NVS_SIZE, 0x1000)
        if board.nvs()[at : at + 0x1000] != b"\xff" * 0x1000
    ]  # fmt: skip
    assert 0 < len(used) < DEFAULT_NVS_SIZE // 0x1000
    board.reads.clear()
    before = board.nvs()
    provision_board(board, full_request(tmp_path, force=True, rotate=True, operator_names=(),
                                         speed_lim_mm_s=None, wifi_ssid=None, wifi_password=None,
                                         host=None))  # fmt: skip
    read = sorted({(o - DEFAULT_NVS_OFFSET) // 0x1000 for o, n in _nvs_reads(board)
                   for o in range(o, o + n, 0x1000)})  # fmt: skip
    assert read == used  # every page in use, and none of the erased ones
    # what was read is what the board held: --rotate kept every other key from it
    old, new = read_layout(before), read_layout(board.nvs())
    assert new["operators"] == old["operators"] and new["wifi"] == old["wifi"]
    assert new["security"]["dtls_psk"] != old["security"]["dtls_psk"]


def test_readback_verify_reads_the_whole_partition_back(tmp_path: Path) -> None:
    board = FakeBoard()
    provision_board(board, full_request(tmp_path, verify="readback"))
    assert (DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE) in _nvs_reads(board)


def test_a_long_partition_table_is_read_to_its_end(tmp_path: Path) -> None:
    rows = [Partition(f"app{n}", 0x00, 0x10 + n, 0x200000 + n * 0x10000, 0x10000)
            for n in range(20)]  # fmt: skip
    table = PartitionTable((*DEFAULT_PARTITION_TABLE.partitions, *rows))
    board = FakeBoard(table)
    provision_board(board, full_request(tmp_path))
    assert (PARTITION_TABLE_OFFSET + TABLE_FIRST_READ, 0xC00 - TABLE_FIRST_READ) in board.reads
    assert read_layout(board.nvs())["security"]["dtls_id"] == NvsValue("string", IDENTITY)


# -- dry run ------------------------------------------------------------------------


def test_dry_run_image_equals_what_the_board_would_get_in_layout(tmp_path: Path) -> None:
    result = dry_run(full_request(tmp_path), MAC, tmp_path / "nvs.bin")
    assert stat.S_IMODE((tmp_path / "nvs.bin").stat().st_mode) == 0o600
    nvs = read_layout((tmp_path / "nvs.bin").read_bytes())
    creds = load_credentials(tmp_path / "robot.json").psk_store()
    assert nvs["security"]["dtls_psk"].value == creds[IDENTITY]
    assert result.image == (tmp_path / "nvs.bin").read_bytes()


def test_dry_run_refuses_rotate(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="--rotate needs the board's current NVS"):
        dry_run(ProvisionRequest(rotate=True), MAC, tmp_path / "nvs.bin")


def test_ctrl_c_while_writing_says_partial(tmp_path: Path) -> None:
    class Interrupted(FakeBoard):
        def write_flash(self, offset: int, data: bytes, progress: ProgressFn | None = None) -> None:
            self.writes += 1
            raise KeyboardInterrupt

    board = Interrupted()
    with pytest.raises(BoardError) as info:
        provision_board(board, full_request(tmp_path))
    assert info.value.state is BoardState.PARTIAL
    assert "interrupted while writing" in str(info.value)
    assert list(tmp_path.iterdir()) == []
