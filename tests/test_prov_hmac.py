"""``provision-keys --encrypt --scheme hmac`` on an in-memory board with the eFuse model: the
HMAC key burned once into a free key block (read-protected), the store encrypted with the
XTS keys the board's HMAC peripheral derives, the firmware port booting with them, --rotate
and the relay latch, the ledger's scheme, and the refusals (board untouched)."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest
from test_prov_flow import FakeBoard, Recorder, full_request

from firmware_ref.nvs.mount import nvs_flash_init, nvs_security_keys
from firmware_ref.nvs.sec_provider import keys_from_hmac
from firmware_ref.nvs.settings_store import NvsSettingsStore
from firmware_ref.partitions import DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE
from firmware_ref.settings import PersistedSettings
from provisioning.credentials import load_credentials
from provisioning.encryption import hmac_nvs_keys, read_hmac_key, table_with_keys_partition
from provisioning.errors import BoardError, ValidationError
from provisioning.flasher import KeyBlockState
from provisioning.flow import ProvisionRequest, ledger_entry, provision_board
from provisioning.identity import MacAddress
from rig.sim import efuse as efc
from rig.sim.efuse import Efuses, KeyPurpose

pytestmark = pytest.mark.req("PROV-PSK")


class HmacBoard(FakeBoard):
    """A FakeBoard whose chip has eFuses and the HMAC peripheral (no flash encryption)."""

    def __init__(self) -> None:
        super().__init__()
        self.efuses = Efuses()
        self.burns: list[int] = []

    @property
    def flash_size(self) -> int:
        return self.flash.size

    def efuse_key_blocks(self) -> tuple[KeyBlockState, ...]:
        words = self.efuses.read_words()
        out = []
        for n in range(efc.KEY_BLOCKS):
            block = self.efuses.key_block(n)
            base = efc.RD_BLOCK_BASE[efc.FIRST_KEY_BLOCK + n]
            zeros = all(words.get(base + 4 * i, 0) == 0 for i in range(8))
            out.append(KeyBlockState(n, "USER" if block is None else block.purpose.name,
                                     block is None, bool(block and block.read_protected), zeros))
        return tuple(out)

    def burn_hmac_key(self, block: int, key: bytes) -> None:
        self.burns.append(block)
        self.efuses.burn_key(block, key, KeyPurpose.HMAC_UP)

    def _store(self) -> NvsSettingsStore:
        # what EmulatedBoard._mount_settings does: the HMAC scheme with the HMAC_UP block
        keys = nvs_security_keys(self.flash, None, self.efuses,
                                 self.efuses.find(KeyPurpose.HMAC_UP))
        return NvsSettingsStore(nvs_flash_init(self.flash, keys=keys))

    def boot(self) -> PersistedSettings:
        return self._store().load()

    def latch_relay_fault(self) -> None:
        self._store().save_relay_faults(3, True)


def hmac_request(tmp_path: Path, **kw: object) -> ProvisionRequest:
    return full_request(tmp_path, encrypt=True, scheme="hmac", **kw)


def windows(secret: bytes) -> list[bytes]:
    return [secret[i : i + 8] for i in range(len(secret) - 7)]


def test_hmac_provision_burns_once_boots_and_the_flash_holds_no_secret(tmp_path: Path) -> None:
    board = HmacBoard()
    board.efuses.burn_key(0, bytes(range(1, 33)), KeyPurpose.USER, read_protect=False)  # taken
    result = provision_board(board, hmac_request(tmp_path), Recorder())
    assert result.encrypted and result.scheme == "hmac" and result.hmac_block == 1
    assert board.burns == [1]
    key_path = tmp_path / "robot-hmac-key.bin"
    assert result.keys_path == key_path and stat.S_IMODE(key_path.stat().st_mode) == 0o600
    key = read_hmac_key(key_path)
    # the host's derivation is the board's HMAC peripheral's
    assert keys_from_hmac(board.efuses, 1) == hmac_nvs_keys(key)
    blocks = board.efuse_key_blocks()
    assert blocks[1].purpose == "HMAC_UP" and blocks[1].read_protected and blocks[1].reads_as_zeros
    settings = board.boot()
    creds = load_credentials(tmp_path / "robot.json")
    assert settings.provisioned and settings.robot_psk is not None
    assert settings.robot_psk.key == creds.psk_store()[settings.robot_psk.identity]
    assert {op.identity for op in settings.operator_psks} == {"op-alice", "op-bob"}
    derived = hmac_nvs_keys(key)
    # every sector of the flash that is not erased (the rest cannot hold a byte of anything)
    erased = b"\xff" * 0x1000
    flash = b"".join(sector for at in range(0, board.flash.size, 0x1000)
                     if (sector := board.flash.read(at, 0x1000)) != erased)
    assert len(flash) >= 0x2000  # the table and the store at least
    for secret in [e.key for e in creds.identities] + [key, derived.eky, derived.tky,
                                                       b"correct horse"]:
        assert not any(w in flash for w in windows(secret))
    assert ledger_entry(result, hmac_request(tmp_path)).body()["scheme"] == "hmac"


def test_rotate_and_relay_latch_on_an_hmac_board_burn_nothing_again(tmp_path: Path) -> None:
    board = HmacBoard()
    provision_board(board, hmac_request(tmp_path))
    key_before = read_hmac_key(tmp_path / "robot-hmac-key.bin")
    board.latch_relay_fault()
    assert board.boot().relay_fault_latched
    rotated = provision_board(board, ProvisionRequest(
        rotate=True, encrypt=True, scheme="hmac", credentials_out=tmp_path / "robot.json",
        force=True))
    assert rotated.rotated and "safety/relay_latch" in rotated.kept_keys
    after = board.boot()
    new = load_credentials(tmp_path / "robot.json").psk_store()
    assert after.provisioned and after.relay_fault_latched and after.robot_psk is not None
    assert after.robot_psk.key == new[after.robot_psk.identity]
    assert after.wifi_password == "correct horse battery"
    assert board.burns == [0]  # the board's key was kept, not burned again
    assert read_hmac_key(tmp_path / "robot-hmac-key.bin") == key_before
    provision_board(board, ProvisionRequest(encrypt=True, scheme="hmac",
                                            credentials_out=tmp_path / "robot.json", force=True))
    again = board.boot()
    assert again.provisioned and again.relay_fault_latched and again.operator_psks == ()


def test_a_plain_board_converted_to_hmac_keeps_its_latch(tmp_path: Path) -> None:
    board = HmacBoard()
    provision_board(board, full_request(tmp_path))
    NvsSettingsStore(nvs_flash_init(board.flash)).save_relay_faults(3, True)
    provision_board(board, hmac_request(tmp_path, force=True))
    after = board.boot()
    assert after.provisioned and after.relay_fault_latched


def test_a_given_hmac_key_file_is_the_one_burned(tmp_path: Path) -> None:
    board = HmacBoard()
    key_file = tmp_path / "line-key.bin"
    key_file.write_bytes(bytes(range(100, 132)))
    result = provision_board(board, hmac_request(tmp_path, hmac_key_file=key_file))
    assert result.keys_path == key_file and not (tmp_path / "robot-hmac-key.bin").exists()
    assert keys_from_hmac(board.efuses, 0) == hmac_nvs_keys(bytes(range(100, 132)))
    assert board.boot().provisioned


def _untouched(board: HmacBoard, request: ProvisionRequest, match: str,
               error: type[Exception] = BoardError) -> None:
    before = board.flash.read(0, 0x400000)
    burns = list(board.burns)
    with pytest.raises(error, match=match):
        provision_board(board, request)
    assert board.flash.read(0, 0x400000) == before and board.burns == burns


def test_refusals_leave_the_board_and_its_efuses_untouched(tmp_path: Path) -> None:
    # an HMAC key already burned that this host has no copy of: eFuses cannot be redone
    board = HmacBoard()
    provision_board(board, hmac_request(tmp_path))
    (tmp_path / "robot-hmac-key.bin").unlink()
    _untouched(board, hmac_request(tmp_path, force=True), "already holds an HMAC_UP key")
    # every key block used
    full = HmacBoard()
    for n in range(efc.KEY_BLOCKS):
        full.efuses.burn_key(n, bytes([n + 1]) * 32, KeyPurpose.USER, read_protect=False)
    _untouched(full, hmac_request(tmp_path / "x", credentials_out=tmp_path / "full.json"),
               "every eFuse key block")
    # a table with nvs_keys belongs to the flash-encryption scheme
    fe = HmacBoard()
    from firmware_ref.partitions import read_partition_table, write_partition_table

    write_partition_table(fe.flash, table_with_keys_partition(read_partition_table(fe.flash),
                                                              fe.flash.size))
    _untouched(fe, hmac_request(tmp_path, credentials_out=tmp_path / "fe.json"),
               "--scheme flash-enc")
    # a key file that is not 32 bytes
    short = tmp_path / "short.bin"
    short.write_bytes(b"\x01" * 16)
    _untouched(HmacBoard(), hmac_request(tmp_path, hmac_key_file=short,
                                         credentials_out=tmp_path / "s.json"),
               "32 bytes", ValidationError)
    with pytest.raises(ValidationError, match="belong to --encrypt"):
        ProvisionRequest(scheme="hmac").check()


def test_nvs_partition_is_where_the_store_is(tmp_path: Path) -> None:
    board = HmacBoard()
    provision_board(board, hmac_request(tmp_path))
    nvs = board.flash.read(DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE)
    assert b"robot-" not in nvs and nvs != b"\xff" * len(nvs)


class MacHmacBoard(HmacBoard):
    def __init__(self, mac: str) -> None:
        super().__init__()
        self._mac = MacAddress.parse(mac)

    @property
    def mac(self) -> MacAddress:
        return self._mac


def test_batch_hmac_gives_each_board_its_own_efuse_key_and_a_rerun_finishes(
    tmp_path: Path,
) -> None:
    import contextlib
    from collections.abc import Iterator

    from provisioning import ledger
    from provisioning.batch import BatchRequest, run_batch
    from provisioning.flasher import Board
    from provisioning.flow import SilentReporter

    boards = {f"p{i}": MacHmacBoard(f"AA:BB:CC:00:00:{i:02X}") for i in range(3)}
    boards["p1"].fail_write_after = 3000  # the link drops writing the store (after the burn)

    @contextlib.contextmanager
    def open_board(port: str) -> Iterator[Board]:
        yield boards[port]

    request = BatchRequest(ports=tuple(boards), template=ProvisionRequest(
        operator_names=("alice",), encrypt=True, scheme="hmac"),
        credentials_dir=tmp_path / "creds", ledger=tmp_path / "L.jsonl")
    rows = {r.port: r for r in run_batch(request, open_board, lambda _p: SilentReporter())}
    assert [rows[p].ok for p in boards] == [True, False, True]
    boards["p1"].fail_write_after = None
    again = {r.port: r for r in run_batch(request, open_board, lambda _p: SilentReporter())}
    assert again["p0"].result == "already done" and again["p1"].ok
    creds = tmp_path / "creds"
    keys = [read_hmac_key(creds / f"robot-AABBCC00000{i}-hmac-key.bin") for i in range(3)]
    assert len(set(keys)) == 3
    for i in range(3):
        board = boards[f"p{i}"]
        assert board.burns == [0]  # the re-run kept p1's burned key
        assert keys_from_hmac(board.efuses, 0) == hmac_nvs_keys(keys[i])
        assert board.boot().provisioned
    records = ledger.read_records(tmp_path / "L.jsonl")
    assert len(records) == 3 and all(r["scheme"] == "hmac" for r in records)


def test_hmac_key_block_burns_that_block_and_refuses_a_used_one(tmp_path: Path) -> None:
    board = HmacBoard()
    board.efuses.burn_key(1, bytes([7]) * 32, KeyPurpose.XTS_AES_128_KEY)  # used, hidden
    _untouched(board, hmac_request(tmp_path, hmac_key_block=1),
               "BLOCK_KEY1 is already used .purpose XTS_AES_128_KEY, read-protected")
    result = provision_board(board, hmac_request(tmp_path, hmac_key_block=4))
    assert result.hmac_block == 4 and board.burns == [4] and board.boot().provisioned
    # the key is in block 4 now: a firmware configured for another block is refused
    _untouched(board, hmac_request(tmp_path, force=True, hmac_key_block=2),
               "CONFIG_NVS_SEC_HMAC_EFUSE_KEY_ID=4")
    provision_board(board, hmac_request(tmp_path, force=True, hmac_key_block=4))
    assert board.burns == [4] and board.boot().provisioned
    with pytest.raises(ValidationError, match=r"is 0\.\.5"):
        ProvisionRequest(encrypt=True, scheme="hmac", hmac_key_block=6).check()


def test_the_relay_service_clears_a_latch_on_an_hmac_board_only_with_its_key(
    tmp_path: Path,
) -> None:
    from provisioning.service import clear_relay_fault

    board = HmacBoard()
    provision_board(board, hmac_request(tmp_path))
    board.latch_relay_fault()
    assert board.boot().relay_fault_latched
    with pytest.raises(BoardError, match="--hmac-key"):
        clear_relay_fault(board)  # no nvs_keys partition, but the store is encrypted
    done = clear_relay_fault(board, hmac_nvs_keys(read_hmac_key(tmp_path / "robot-hmac-key.bin")))
    assert done.written and done.encrypted
    after = board.boot()
    assert after.provisioned and not after.relay_fault_latched
