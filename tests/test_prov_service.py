"""``provision-keys service clear-relay-fault`` against in-memory boards: only the relay fault
count and latch change, the firmware then boots with them cleared, a power cut at any write
never boots a half store as provisioned, encrypted stores need their keys, and the ledger
records the service without a key."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from test_prov_encrypted import EncBoard, enc_request
from test_prov_flow import FakeBoard, Recorder, full_request
from test_prov_hmac import HmacBoard, hmac_request

from firmware_ref.nvs import Nvs
from firmware_ref.nvs.settings_store import NvsSettingsStore
from firmware_ref.partitions import DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE, PartitionFlash
from provisioning import ledger
from provisioning.encryption import read_hmac_key_file, read_keys_file
from provisioning.errors import BoardError, ValidationError
from provisioning.flow import ProvisionRequest, provision_board
from provisioning.image import NvsValue, read_layout
from provisioning.service import clear_relay_fault, ledger_entry, plan_clear_relay_fault

pytestmark = pytest.mark.req("SAFE-RELAY")


def firmware_store(board: FakeBoard) -> NvsSettingsStore:
    """The board's NVS as the firmware mounts it (its own writer appends the fault entries)."""
    return NvsSettingsStore(Nvs(PartitionFlash(board.flash, (DEFAULT_NVS_OFFSET,
                                                             DEFAULT_NVS_SIZE))))


def faulted_board(tmp_path: Path, count: int = 3, latched: bool = True) -> FakeBoard:
    board = FakeBoard()
    provision_board(board, full_request(tmp_path))
    firmware_store(board).save_relay_faults(count, latched)  # what the firmware does
    return board


def test_only_the_relay_entries_change_and_the_firmware_boots_cleared(tmp_path: Path) -> None:
    board = faulted_board(tmp_path)
    before = read_layout(board.nvs())
    assert before["safety"]["relay_latch"] == NvsValue("u8", 1)
    booted = firmware_store(board).load()
    assert booted.relay_fault_latched and booted.robot_psk is not None
    rec = Recorder()
    result = clear_relay_fault(board, reporter=rec)
    assert result.written and result.before.count == 3 and result.before.latched
    after = read_layout(board.nvs())
    expected = {ns: dict(keys) for ns, keys in before.items()}
    expected["safety"]["relay_faults"] = NvsValue("u8", 0)
    expected["safety"]["relay_latch"] = NvsValue("u8", 0)
    assert after == expected  # keys, operators, Wi-Fi, speed limit, commit: all as they were
    loaded = firmware_store(board).load()
    assert loaded.relay_fault_count == 0 and not loaded.relay_fault_latched
    assert loaded.robot_psk == booted.robot_psk and loaded.operator_psks == booted.operator_psks
    assert loaded.provisioning_interrupted is False
    assert not any("key" in s.lower() and "=" in s for s in rec.steps)


def test_a_board_with_nothing_recorded_is_not_written(tmp_path: Path) -> None:
    board = FakeBoard()
    provision_board(board, full_request(tmp_path))
    writes = board.writes
    result = clear_relay_fault(board)
    assert not result.written and board.writes == writes


def test_an_unprovisioned_or_interrupted_store_is_refused_untouched(tmp_path: Path) -> None:
    board = faulted_board(tmp_path)
    layout = read_layout(board.nvs())
    del layout["security"]["commit"]
    with pytest.raises(ValidationError, match="does not verify"):
        plan_clear_relay_fault(layout)


@pytest.mark.parametrize("cut_at", [0, 1, 2])
def test_a_power_cut_during_the_service_never_boots_a_half_store(tmp_path: Path,
                                                                  cut_at: int) -> None:
    board = faulted_board(tmp_path)
    keys = firmware_store(board).load().robot_psk
    writes_before = board.writes
    real_write = board.write_flash

    def write(offset: int, data: bytes, progress: object = None) -> None:
        if board.writes - writes_before == cut_at:
            board.fail_write_after = len(data) // 2
        real_write(offset, data)

    board.write_flash = write  # type: ignore[method-assign]
    with pytest.raises(BoardError):
        clear_relay_fault(board)
    board.fail_write_after = None
    loaded = firmware_store(board).load()
    # the old store or the new one, or no trusted key at all (unprovisioned: no DTLS, so no
    # motion; provision it again): never a store that verifies with keys missing
    if loaded.robot_psk is not None:
        assert loaded.robot_psk == keys and len(loaded.operator_psks) == 2
        # the service either did not happen or did: the latch with its count, or both 0
        assert (loaded.relay_fault_count, loaded.relay_fault_latched) in ((3, True), (0, False))
    else:
        assert loaded.operator_psks == ()


def test_encrypted_store_needs_its_keys_and_keeps_them(tmp_path: Path) -> None:
    board = EncBoard()
    provision_board(board, enc_request(tmp_path), Recorder())
    board.latch_relay_fault()
    assert board.boot().relay_fault_latched
    with pytest.raises(ValidationError, match="encrypted"):
        clear_relay_fault(board)
    keys = read_keys_file(tmp_path / "robot-nvs-keys.bin")
    result = clear_relay_fault(board, keys)
    assert result.written and result.encrypted
    booted = board.boot()
    assert not booted.relay_fault_latched and booted.relay_fault_count == 0
    assert booted.robot_psk is not None and not booted.provisioning_interrupted


def test_an_hmac_board_needs_its_efuse_key_and_keeps_its_store(tmp_path: Path) -> None:
    """The HMAC scheme leaves no nvs_keys partition in the table: the key material, not the
    table, says the store is encrypted, and without it the service refuses untouched."""
    board = HmacBoard()
    provision_board(board, hmac_request(tmp_path), Recorder())
    board.latch_relay_fault()
    writes = board.writes
    with pytest.raises(BoardError, match="--hmac-key"):
        clear_relay_fault(board)
    with pytest.raises(ValidationError, match="wrong key file"):
        clear_relay_fault(board, read_keys_file_of_other_board(tmp_path))
    assert board.writes == writes and board.boot().relay_fault_latched
    result = clear_relay_fault(board, read_hmac_key_file(tmp_path / "robot-hmac-key.bin"))
    assert result.written and result.encrypted
    booted = board.boot()
    assert not booted.relay_fault_latched and booted.relay_fault_count == 0
    assert booted.robot_psk is not None and booted.wifi_password == "correct horse battery"


def read_keys_file_of_other_board(tmp_path: Path) -> Any:
    other = tmp_path / "other"
    other.mkdir()
    provision_board(HmacBoard(), hmac_request(other))
    return read_hmac_key_file(other / "robot-hmac-key.bin")


def test_the_ledger_records_the_service_without_a_key(tmp_path: Path) -> None:
    board = faulted_board(tmp_path)
    result = clear_relay_fault(board)
    path = tmp_path / "ledger.jsonl"
    provision_board(FakeBoard(), ProvisionRequest(credentials_out=tmp_path / "other.json"))
    doc = ledger.append(path, ledger_entry(result))
    assert doc["action"] == "service-clear-relay-fault" and doc["verify"] == "passed"
    text = path.read_text()
    creds = json.loads((tmp_path / "robot.json").read_text())
    for ident in creds["identities"]:
        assert ident["key"] not in text
    assert ledger.verify(path).ok


@pytest.mark.parametrize("argv, says", [
    ([], "give --port PORT or --target"),
    (["--port", "socket://127.0.0.1:9", "--target", "board:uart=u,host=h,rom=r"], "once"),
    (["--target", "board:uart=/dev/null,host=127.0.0.1"], "no ROM port"),
    (["--port", "socket://127.0.0.1:9", "--nvs-keys", "a", "--hmac-key", "b"], "once"),
])
def test_the_command_line_refuses_bad_input_in_one_line(capsys: pytest.CaptureFixture[str],
                                                        argv: list[str], says: str) -> None:
    from provisioning.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["service", "clear-relay-fault", *argv])
    err = capsys.readouterr().err
    assert exc.value.code != 0 and says in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
