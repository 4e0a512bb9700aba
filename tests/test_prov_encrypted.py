"""``provision-keys --encrypt`` on an in-memory board with eFuses and flash encryption: what
reaches the flash (ciphertext only), what the firmware boots with, the key partition and
table, --rotate and the relay latch through encrypted stores, and the refusals."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest
from test_prov_flow import MAC, FakeBoard, Recorder, full_request

from firmware_ref.nvs.encrypted import NvsSecurityKeys
from firmware_ref.nvs.mount import nvs_flash_init, nvs_security_keys
from firmware_ref.nvs.settings_store import NvsSettingsStore
from firmware_ref.partitions import DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE, read_partition_table
from firmware_ref.settings import PersistedSettings
from provisioning.credentials import load_credentials
from provisioning.encryption import keys_partition_of, read_keys_file
from provisioning.errors import BoardError, BoardState
from provisioning.flasher import ProgressFn
from provisioning.flow import ProvisionRequest, dry_run, provision_board
from provisioning.identity import MacAddress
from provisioning.image import read_layout
from provisioning.inspect import Source, clear_summary, decrypted_source, looks_encrypted
from rig.sim.efuse import Efuses

pytestmark = pytest.mark.req("PROV-PSK")
KEYS_AT = 0x110000


class EncBoard(FakeBoard):
    """A FakeBoard whose chip has eFuses: encrypted writes go through the XTS engine."""

    def __init__(self, flash_encryption: bool = True) -> None:
        super().__init__()
        self.efuses = Efuses()
        if flash_encryption:
            self.efuses.ensure_flash_encryption()
        self.encrypted_writes: list[int] = []

    @property
    def flash_size(self) -> int:
        return self.flash.size

    def flash_encryption_enabled(self) -> bool:
        return self.efuses.flash_encryption_enabled

    def write_flash_encrypted(
        self, offset: int, data: bytes, progress: ProgressFn | None = None
    ) -> None:
        self.encrypted_writes.append(offset)
        self.write_flash(offset, self.efuses.flash_encrypt(offset, data), progress)

    # what the firmware's main does at boot (EmulatedBoard._mount_settings)
    def read_decrypted(self, address: int, length: int) -> bytes:
        return self.efuses.flash_decrypt(address, self.flash.read(address, length))

    def read_raw(self, address: int, length: int) -> bytes:
        return self.flash.read(address, length)

    def boot(self) -> PersistedSettings:
        keys = nvs_security_keys(self.flash, self)
        return NvsSettingsStore(nvs_flash_init(self.flash, keys=keys)).load()

    def latch_relay_fault(self) -> None:
        """The firmware latching a permanent relay fault into its (encrypted) NVS."""
        keys = nvs_security_keys(self.flash, self)
        NvsSettingsStore(nvs_flash_init(self.flash, keys=keys)).save_relay_faults(3, True)


def enc_request(tmp_path: Path, **kw: object) -> ProvisionRequest:
    return full_request(tmp_path, encrypt=True, **kw)


def secrets_of(tmp_path: Path, name: str = "robot.json") -> list[bytes]:
    creds = load_credentials(tmp_path / name)
    keys = read_keys_file(tmp_path / f"{Path(name).stem}-nvs-keys.bin")
    return [e.key for e in creds.identities] + [keys.eky, keys.tky, b"correct horse"]


def assert_nowhere(secrets: list[bytes], data: bytes) -> None:
    for s in secrets:
        # no 8-byte window of any key or of the password is in the flash
        assert not any(s[i : i + 8] in data for i in range(len(s) - 7))


def test_encrypted_provision_boots_and_the_flash_holds_no_secret(tmp_path: Path) -> None:
    board = EncBoard()
    result = provision_board(board, enc_request(tmp_path), Recorder())
    assert result.encrypted and result.keys_path == tmp_path / "robot-nvs-keys.bin"
    assert stat.S_IMODE(result.keys_path.stat().st_mode) == 0o600
    table = read_partition_table(board.flash)
    kp = keys_partition_of(table)
    assert kp is not None and kp.encrypted and kp.offset == KEYS_AT
    assert board.encrypted_writes == [KEYS_AT]
    assert_nowhere(secrets_of(tmp_path), board.flash.read(0, 0x200000))
    settings = board.boot()
    creds = load_credentials(tmp_path / "robot.json").psk_store()
    assert settings.provisioned and settings.robot_psk is not None
    assert settings.robot_psk.key == creds[settings.robot_psk.identity]
    assert {op.identity for op in settings.operator_psks} == {"op-alice", "op-bob"}
    assert settings.wifi_password == "correct horse battery"
    # the host copy decrypts exactly what the board holds
    keys = read_keys_file(result.keys_path)
    assert read_layout(decrypted_source(Source("b", board.nvs()), keys).partition_image)


def test_rotate_and_relay_latch_carry_over_on_an_encrypted_board(tmp_path: Path) -> None:
    board = EncBoard()
    provision_board(board, enc_request(tmp_path))
    keys_before = read_keys_file(tmp_path / "robot-nvs-keys.bin")
    board.latch_relay_fault()
    assert board.boot().relay_fault_latched
    rotated = provision_board(board, ProvisionRequest(
        rotate=True, encrypt=True, credentials_out=tmp_path / "robot.json", force=True))
    assert rotated.rotated and "safety/relay_latch" in rotated.kept_keys
    after = board.boot()
    assert after.provisioned and after.relay_fault_latched
    assert after.wifi_password == "correct horse battery"
    # the board's keys decrypted its store: they are kept, nothing written to nvs_keys again
    assert read_keys_file(tmp_path / "robot-nvs-keys.bin") == keys_before
    assert board.encrypted_writes == [KEYS_AT]
    # a fresh provision carries the latch too (SAFE-RELAY) and keeps the keys
    provision_board(board, ProvisionRequest(encrypt=True, credentials_out=tmp_path / "robot.json",
                                            force=True))
    again = board.boot()
    assert again.provisioned and again.relay_fault_latched and again.operator_psks == ()


def test_a_plain_board_converted_to_encrypted_keeps_its_latch(tmp_path: Path) -> None:
    board = EncBoard()
    provision_board(board, full_request(tmp_path))
    from firmware_ref.partitions import PartitionFlash

    plain = NvsSettingsStore(nvs_flash_init(board.flash))
    plain.save_relay_faults(3, True)
    del plain
    provision_board(board, enc_request(tmp_path, force=True))
    assert board.boot().relay_fault_latched and board.boot().provisioned
    window = PartitionFlash(board.flash, (DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE))
    assert looks_encrypted(window.read(0, DEFAULT_NVS_SIZE))


def test_without_the_keys_file_a_rotate_is_refused_untouched(tmp_path: Path) -> None:
    board = EncBoard()
    provision_board(board, enc_request(tmp_path))
    (tmp_path / "robot-nvs-keys.bin").unlink()
    before = board.flash.snapshot()
    with pytest.raises(BoardError, match="--rotate cannot read") as err:
        provision_board(board, ProvisionRequest(
            rotate=True, encrypt=True, credentials_out=tmp_path / "robot.json", force=True))
    assert err.value.state is BoardState.UNTOUCHED
    assert board.flash.snapshot() == before
    # a fresh provision then works: new keys written, the old store replaced
    rec = Recorder()
    provision_board(board, enc_request(tmp_path, force=True), rec)
    assert any("keys this host does not hold" in s for s in rec.steps)
    assert board.boot().provisioned
    assert board.encrypted_writes == [KEYS_AT, KEYS_AT]


def test_refusals_leave_the_board_untouched(tmp_path: Path) -> None:
    board = EncBoard(flash_encryption=False)
    before = board.flash.snapshot()
    with pytest.raises(BoardError, match="flash encryption is not enabled") as err:
        provision_board(board, enc_request(tmp_path))
    assert err.value.state is BoardState.UNTOUCHED and board.flash.snapshot() == before
    # a plain provisioning of an encrypted board would write a store it cannot mount
    enc = EncBoard()
    provision_board(enc, enc_request(tmp_path))
    before = enc.flash.snapshot()
    with pytest.raises(BoardError, match="add --encrypt"):
        provision_board(enc, full_request(tmp_path, force=True))
    assert enc.flash.snapshot() == before


def test_a_link_lost_writing_the_keys_says_partial_and_a_rerun_completes(tmp_path: Path) -> None:
    board = EncBoard()
    board.fail_write_after = 100  # the first write is the new table
    with pytest.raises(BoardError) as err:
        provision_board(board, enc_request(tmp_path))
    assert err.value.state is BoardState.PARTIAL
    board.fail_write_after = None
    provision_board(board, enc_request(tmp_path, force=True))
    assert board.boot().provisioned


def test_inspect_without_keys_shows_only_the_clear_parts(tmp_path: Path) -> None:
    board = EncBoard()
    provision_board(board, enc_request(tmp_path))
    image = board.nvs()
    summary = clear_summary(image)
    assert summary["encrypted"] and summary["entries_written"] > 10
    assert summary["pages"][0]["state"] == "active"
    assert "security" not in repr(summary)
    wrong = NvsSecurityKeys(b"\x01" * 32, b"\x02" * 32)
    with pytest.raises(Exception, match="decrypt none of its entries"):
        decrypted_source(Source("nvs", image), wrong)


def test_dry_run_encrypt_writes_the_image_and_its_keys(tmp_path: Path) -> None:
    result = dry_run(ProvisionRequest(encrypt=True, operator_names=("alice",)), MAC,
                     tmp_path / "nvs.bin")
    keys_file = tmp_path / "nvs-nvs-keys.bin"
    assert result.encrypted and result.keys_path == keys_file
    assert stat.S_IMODE(keys_file.stat().st_mode) == 0o600
    image = (tmp_path / "nvs.bin").read_bytes()
    assert looks_encrypted(image)
    layout = read_layout(decrypted_source(Source("x", image), read_keys_file(keys_file))
                         .partition_image)
    assert layout["operators"]["id0"].value == "op-alice"


def test_cli_dry_run_encrypt_then_inspect_with_and_without_the_keys(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from test_prov_cli import run

    image, creds = tmp_path / "nvs.bin", tmp_path / "robot.json"
    code, out, err = run(capsys, "--dry-run", "--mac", str(MAC), "--image-out", str(image),
                         "--credentials-out", str(creds), "--encrypt", "--operator", "alice")
    assert code == 0, err
    keys_file = tmp_path / "robot-nvs-keys.bin"
    assert f"NVS keys: {keys_file}" in out
    secrets = [e.key.hex() for e in load_credentials(creds).identities]
    # without the key material: only what is in the clear
    code, out, err = run(capsys, "inspect", str(image), "--json", "--show-secrets")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["encrypted"] is True and doc["entries_written"] > 0
    assert not any(s in out for s in secrets) and "op-alice" not in out
    code, out, _ = run(capsys, "inspect", str(image))
    assert "encrypted NVS" in out and "--nvs-keys" in out
    # with them: the usual contract, secrets redacted unless asked
    code, out, err = run(capsys, "inspect", str(image), "--json", "--nvs-keys", str(keys_file))
    assert code == 0, err
    doc = json.loads(out)
    assert doc["operators"]["id0"]["value"] == "op-alice"
    assert doc["security"]["dtls_psk"]["redacted"] is True
    code, out, _ = run(capsys, "inspect", str(image), "--json", "--show-secrets",
                       "--nvs-keys", str(keys_file))
    assert json.loads(out)["security"]["dtls_psk"]["value"] in secrets
    # wrong key material: one line, nothing shown
    (tmp_path / "hmac.bin").write_bytes(b"\x07" * 32)
    code, out, err = run(capsys, "inspect", str(image), "--hmac-key", str(tmp_path / "hmac.bin"))
    assert code == 1 and "decrypt none of its entries" in err and len(err.splitlines()) == 1
    code, _, err = run(capsys, "--dry-run", "--mac", str(MAC), "--image-out",
                       str(tmp_path / "x.bin"), "--nvs-keys", str(keys_file))
    assert code == 2 and "--nvs-keys belongs to --encrypt" in err


def test_inspect_reads_an_hmac_scheme_image_with_the_efuse_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An image encrypted with the HMAC scheme's keys (the emulated HMAC peripheral derives
    them from the eFuse key, as the board would) reads with --hmac-key."""
    import json

    from test_prov_cli import run

    from firmware_ref.nvs.sec_provider import keys_from_hmac
    from provisioning.flow import plan_fresh
    from provisioning.image import build_image
    from rig.sim.efuse import KeyPurpose

    hmac_key = bytes(range(1, 33))
    efuses = Efuses()
    efuses.burn_key(3, hmac_key, KeyPurpose.HMAC_UP)
    layout = plan_fresh(ProvisionRequest(operator_names=("bob",)), MAC, None).layout()
    image = tmp_path / "nvs.bin"
    image.write_bytes(build_image(layout, DEFAULT_NVS_SIZE, keys_from_hmac(efuses, 3)))
    (tmp_path / "hmac.bin").write_bytes(hmac_key)
    code, out, err = run(capsys, "inspect", str(image), "--json", "--hmac-key",
                         str(tmp_path / "hmac.bin"))
    assert code == 0, err
    assert json.loads(out)["operators"]["id0"]["value"] == "op-bob"


class MacEncBoard(EncBoard):
    def __init__(self, mac: str, flash_encryption: bool = True) -> None:
        super().__init__(flash_encryption)
        self._mac = MacAddress.parse(mac)

    @property
    def mac(self) -> MacAddress:
        return self._mac


def test_batch_encrypt_one_dead_mid_write_and_one_without_flash_encryption(
    tmp_path: Path,
) -> None:
    import contextlib
    from collections.abc import Iterator

    from provisioning import ledger
    from provisioning.batch import BatchRequest, run_batch
    from provisioning.flasher import Board
    from provisioning.flow import SilentReporter

    boards = {f"p{i}": MacEncBoard(f"AA:BB:CC:00:00:{i:02X}", flash_encryption=i != 3)
              for i in range(4)}
    boards["p2"].fail_write_after = 3000

    @contextlib.contextmanager
    def open_board(port: str) -> Iterator[Board]:
        yield boards[port]

    request = BatchRequest(ports=tuple(boards), template=ProvisionRequest(
        operator_names=("alice",), encrypt=True), credentials_dir=tmp_path / "creds",
        ledger=tmp_path / "L.jsonl")
    rows = {r.port: r for r in run_batch(request, open_board, lambda _p: SilentReporter())}
    assert [rows[p].ok for p in boards] == [True, True, False, False]
    assert rows["p2"].result == "FAILED mid-write"
    assert "flash encryption is not enabled" in rows["p3"].advice
    boards["p2"].fail_write_after = None
    again = {r.port: r for r in run_batch(request, open_board, lambda _p: SilentReporter())}
    assert again["p0"].result == "already done" and again["p2"].ok
    creds = tmp_path / "creds"
    nvs_keys = [read_keys_file(creds / f"robot-AABBCC00000{i}-nvs-keys.bin") for i in (0, 1, 2)]
    assert len({k.eky for k in nvs_keys} | {k.tky for k in nvs_keys}) == 6  # all distinct
    for i in (0, 1, 2):
        assert boards[f"p{i}"].boot().provisioned
        assert stat.S_IMODE((creds / f"robot-AABBCC00000{i}-nvs-keys.bin").stat().st_mode) == 0o600
    records = ledger.read_records(tmp_path / "L.jsonl")
    assert len(records) == 3 and all(r["encrypted"] for r in records)
