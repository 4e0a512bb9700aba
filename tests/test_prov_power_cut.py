"""A power cut at any byte of provisioning's flash writes, as esptool's flasher stub does them
(each sector erased just ahead of the bytes written into it), never boots a half-old,
half-new key store as provisioned: the firmware boots the complete old store, the complete
new one, or "provisioning interrupted" (unprovisioned: DTLS refused, motors off).

The writes are the ones ``provision_board`` really issues (recorded from a run); every cut
of them is then replayed on a copy of the board's flash and booted with the firmware's own
NVS and settings code. The old defect: one write of the whole image, so a cut at 0x100 of a
3-page store (64 operators) replaced by a 1-operator one booted provisioned with the old
robot key, the old allow-list, no operator keys and the new speed limit.
"""

from __future__ import annotations

import random
import socket
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
from test_prov_encrypted import EncBoard
from test_prov_flow import FakeBoard

from firmware_ref.nvs import Nvs, NvsError, NvsNewVersion, NvsNoFreePages
from firmware_ref.nvs.encrypted import EncryptedFlash, NvsSecurityKeys, decrypt_partition
from firmware_ref.nvs.settings_store import NvsSettingsStore
from firmware_ref.partitions import DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE
from firmware_ref.settings import PersistedSettings
from provisioning.encryption import read_keys_file
from provisioning.flasher import ProgressFn
from provisioning.flow import ProvisionRequest, provision_board
from provisioning.write_order import commit_sectors
from rig.emulator.bench_api import BenchClient
from rig.emulator.board import EmulatorOptions, PortPlan
from rig.emulator.faults import BenchActions
from rig.emulator.process import InProcessEmulator
from rig.sim.flash import MemoryFlash

pytestmark = pytest.mark.req("PROV-PSK")

SECTOR = 4096
MANY = tuple(f"op{n:02d}" for n in range(64))  # 3 NVS pages of keys


class RecordingBoard(FakeBoard):
    """A FakeBoard that keeps every write provisioning issues, in order."""

    def __init__(self) -> None:
        super().__init__()
        self.recorded: list[tuple[int, bytes]] = []

    def write_flash(self, offset: int, data: bytes, progress: ProgressFn | None = None) -> None:
        self.recorded.append((offset - DEFAULT_NVS_OFFSET, data))
        super().write_flash(offset, data, progress)


def boot(partition: bytes) -> PersistedSettings:
    """What the firmware reads at boot (EmulatedBoard._mount_settings: nvs_flash_init, then
    the settings; a partition that cannot be mounted boots with defaults)."""
    flash = MemoryFlash(len(partition), partition)
    try:
        try:
            nvs = Nvs(flash)
        except (NvsNoFreePages, NvsNewVersion):
            flash.erase(0, len(partition))
            nvs = Nvs(flash)
        return NvsSettingsStore(nvs).load()
    except NvsError:
        return PersistedSettings()


@dataclass
class Outcomes:
    old: int = 0
    new: int = 0
    interrupted: int = 0
    tried: int = 0


def cut_offsets(length: int) -> list[int]:
    """Every 0x100, every sector boundary and its neighbours, and a few odd bytes."""
    points = set(range(0, length, 0x100)) | {1, 3, 0x7F, 0x1FF, 0xA55, length - 1}
    for boundary in range(0, length + 1, SECTOR):
        points |= {boundary - 1, boundary, boundary + 1}
    return sorted(p for p in points if 0 <= p < length)


def cut_states(
    start: bytes, writes: list[tuple[int, bytes]], rnd: random.Random
) -> Iterator[tuple[str, bytes]]:
    """The partition at each cut: writes before it done; in the cut one, the sectors up to
    the cut's (and, as the stub erases ahead, zero, one or all further sectors) erased and
    the bytes before the cut written; also a sector whose erase was cut (some bits set)."""
    yield "before the first erase", start
    flash = bytearray(start)
    for w, (offset, data) in enumerate(writes):
        for at in cut_offsets(len(data)):
            here = (at // SECTOR + 1) * SECTOR
            for ahead in {here, min(len(data), here + SECTOR), len(data)}:
                state = bytearray(flash)
                state[offset : offset + ahead] = b"\xff" * ahead
                state[offset : offset + at] = data[:at]
                yield f"write {w} at {at:#x} erased to {ahead:#x}", bytes(state)
            if at % SECTOR == 0:
                # the erase of the sector at ``at`` was cut: some of its bits went to 1
                state = bytearray(flash)
                state[offset : offset + at] = data[:at]
                for i in range(offset + at, offset + at + SECTOR):
                    state[i] |= rnd.getrandbits(8) & rnd.getrandbits(8)
                yield f"write {w} erase of {at:#x} cut", bytes(state)
        flash[offset : offset + len(data)] = data


def provisioned_board(request: ProvisionRequest) -> RecordingBoard:
    board = RecordingBoard()
    provision_board(board, request)
    return board


def replay(board: RecordingBoard, request: ProvisionRequest, seed: int) -> Outcomes:
    """Provision ``board`` again with ``request``, then boot every cut of those writes."""
    before = board.nvs()
    old = boot(before)
    assert old.provisioned
    board.recorded.clear()
    provision_board(board, request)
    new = boot(board.nvs())
    assert new.provisioned and new != old
    out = Outcomes()
    for where, state in cut_states(before, board.recorded, random.Random(seed)):
        got = boot(state)
        out.tried += 1
        if got == old:
            out.old += 1
        elif got == new:
            out.new += 1
        else:
            assert not got.provisioned, f"{where}: booted a mixed store as provisioned"
            assert got.psk_store() == {} and got.robot_psk is None  # DTLS refuses everyone
            out.interrupted += 1
    return out


def test_the_writes_erase_the_old_commit_first_and_write_the_new_one_last() -> None:
    board = provisioned_board(ProvisionRequest(operator_names=MANY, speed_lim_mm_s=600))
    assert [len(d) for _, d in board.recorded] == [DEFAULT_NVS_SIZE, SECTOR]  # blank before
    board.recorded.clear()
    provision_board(board, ProvisionRequest(operator_names=("alice",), speed_lim_mm_s=800))
    (erase, body, commit) = board.recorded
    assert erase[1] == b"\xff" * SECTOR and len(body[1]) == DEFAULT_NVS_SIZE
    assert body[1][commit[0] : commit[0] + SECTOR] == b"\xff" * SECTOR
    assert board.nvs()[commit[0] : commit[0] + SECTOR] == commit[1]


@pytest.mark.parametrize(
    ("first", "second"),
    [
        # the campaign's case: 3 pages of 64 operators replaced by one operator
        (
            ProvisionRequest(operator_names=MANY, speed_lim_mm_s=600),
            ProvisionRequest(
                operator_names=("alice",), speed_lim_mm_s=800, wifi_ssid="Lab",
                wifi_password="correct horse battery",
            ),
        ),
        # and the other way round
        (
            ProvisionRequest(operator_names=("alice",), speed_lim_mm_s=800),
            ProvisionRequest(operator_names=MANY, speed_lim_mm_s=600),
        ),
        # a rotation: only the robot key (and so the commit record) changes
        (ProvisionRequest(operator_names=MANY[:20], speed_lim_mm_s=700),
         ProvisionRequest(rotate=True)),
    ],
    ids=["64-to-1-operators", "1-to-64-operators", "rotate"],
)  # fmt: skip
def test_every_cut_boots_old_new_or_interrupted(
    first: ProvisionRequest, second: ProvisionRequest, capsys: pytest.CaptureFixture[str]
) -> None:
    out = replay(provisioned_board(first), second, seed=12)
    with capsys.disabled():
        print(f"\n{out}")
    assert out.tried > 300
    assert out.old > 0 and out.new > 0 and out.interrupted > 0


def test_a_store_the_firmware_has_written_to_is_replaced_safely_too() -> None:
    # run-time writes (speed limit, relay faults) move items between pages and reclaim them:
    # the old commit record need not be where provision-keys wrote it
    board = provisioned_board(ProvisionRequest(operator_names=MANY[:40], speed_lim_mm_s=500))
    flash = MemoryFlash(DEFAULT_NVS_SIZE, board.nvs())
    store = NvsSettingsStore(Nvs(flash))
    for n in range(300):
        store.save_speed_limit(0.1 + (n % 100) / 1000)
        store.save_relay_faults(n % 3, False)
    board.flash.erase(DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE)
    board.flash.write(DEFAULT_NVS_OFFSET, flash.snapshot())
    out = replay(board, ProvisionRequest(operator_names=("alice",)), seed=5)
    assert out.interrupted > 0 and out.new > 0


def test_the_campaigns_mixed_store_boots_interrupted_on_the_emulator(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The exact state the campaign found (new image to 0x100, erased to the sector end,
    old image after it), put into a running emulator's flash and booted."""
    old = provisioned_board(ProvisionRequest(operator_names=MANY, speed_lim_mm_s=600)).nvs()
    new = provisioned_board(ProvisionRequest(operator_names=("alice",), speed_lim_mm_s=800)).nvs()
    mixed = new[:0x100] + b"\xff" * (SECTOR - 0x100) + old[SECTOR:]
    options = EmulatorOptions(
        state_dir=tmp_path / "state", clock="stepped", ports=PortPlan.from_base(0), pace=False
    )
    with InProcessEmulator(options) as emu:
        client = BenchClient(emu.ready["control"])
        actions = BenchActions(client)
        try:
            board = emu.board
            with board.lock:
                board.flash.erase(DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE)
                board.flash.write(DEFAULT_NVS_OFFSET, mixed)
            actions.power_cycle()
            actions.advance_ms(300)
            assert emu.ready["provisioned"] is False
            assert "provisioning was interrupted" in caplog.text
            assert board.settings.provisioning_interrupted
            # the safety settings load as they are (either image's value is a valid limit)
            assert board.settings.speed_limit_mps in (0.6, 0.8)
            gt = actions.ground_truth()
            assert all(m["drive"] == 0.0 for m in gt["motors"])
            # DTLS is refused: a ClientHello-sized datagram is dropped as unprovisioned
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                sock.sendto(b"\x16\xfe\xfd" + bytes(60), ("127.0.0.1", emu.ready["dtls_port"]))
                for _ in range(50):
                    actions.advance_ms(10)
                    if actions.counters()["net"].get("dtls.dropped_unprovisioned", 0):
                        break
            assert actions.counters()["net"]["dtls.dropped_unprovisioned"] >= 1
        finally:
            client.close()


# -- encrypted NVS (provision-keys --encrypt): the same guarantees for encrypted pages -------


class EncRecordingBoard(EncBoard):
    """An EncBoard keeping the NVS partition's writes (the key partition's are not NVS)."""

    def __init__(self) -> None:
        super().__init__()
        self.recorded: list[tuple[int, bytes]] = []

    def write_flash(self, offset: int, data: bytes, progress: ProgressFn | None = None) -> None:
        if DEFAULT_NVS_OFFSET <= offset < DEFAULT_NVS_OFFSET + DEFAULT_NVS_SIZE:
            self.recorded.append((offset - DEFAULT_NVS_OFFSET, data))
        super().write_flash(offset, data, progress)


def boot_encrypted(partition: bytes, keys: NvsSecurityKeys) -> PersistedSettings:
    """nvs_flash_secure_init on the partition, then the settings (unmountable: defaults)."""
    window = EncryptedFlash(MemoryFlash(len(partition), partition), keys)
    try:
        try:
            nvs = Nvs(window)
        except (NvsNoFreePages, NvsNewVersion):
            window.erase(0, len(partition))
            nvs = Nvs(window)
        return NvsSettingsStore(nvs).load()
    except NvsError:
        return PersistedSettings()


def replay_encrypted(
    tmp_path: Path, first: ProvisionRequest, second: ProvisionRequest, seed: int,
    lose_keys: bool = False,
) -> Outcomes:
    """``first`` then ``second`` with --encrypt on one board; every cut of the second run's
    NVS writes booted with the keys the board holds at that point."""
    creds = {"encrypt": True, "credentials_out": tmp_path / "robot.json", "force": True}
    board = EncRecordingBoard()
    provision_board(board, replace(first, **creds))  # type: ignore[arg-type]
    keys_file = tmp_path / "robot-nvs-keys.bin"
    old_keys = read_keys_file(keys_file)
    before = board.nvs()
    old = boot_encrypted(before, old_keys)
    assert old.provisioned
    if lose_keys:
        keys_file.unlink()  # the host lost its copy: new keys, the old store unreadable
    board.recorded.clear()
    provision_board(board, replace(second, **creds))  # type: ignore[arg-type]
    keys = read_keys_file(keys_file)
    assert (keys == old_keys) != lose_keys
    assert names_hidden(board)
    new = boot_encrypted(board.nvs(), keys)
    assert new.provisioned and new != old
    out = Outcomes()
    for where, state in cut_states(before, board.recorded, random.Random(seed)):
        got = boot_encrypted(state, keys)
        out.tried += 1
        if got == old:
            out.old += 1
        elif got == new:
            out.new += 1
        else:
            assert not got.provisioned, f"{where}: booted a mixed encrypted store as provisioned"
            assert got.psk_store() == {} and got.robot_psk is None
            out.interrupted += 1
    return out


def names_hidden(board: EncBoard) -> bool:
    """The partition holds none of the commit record's text: entries really are ciphertext."""
    return b"security" not in board.nvs() and b"commit" not in board.nvs()


@pytest.mark.parametrize(
    ("first", "second", "lose_keys"),
    [
        (ProvisionRequest(operator_names=MANY, speed_lim_mm_s=600),
         ProvisionRequest(operator_names=("alice",), speed_lim_mm_s=800, wifi_ssid="Lab",
                          wifi_password="correct horse battery"), False),
        (ProvisionRequest(operator_names=("alice",), speed_lim_mm_s=800),
         ProvisionRequest(operator_names=MANY, speed_lim_mm_s=600), False),
        (ProvisionRequest(operator_names=MANY[:20], speed_lim_mm_s=700),
         ProvisionRequest(rotate=True), False),
        # new keys over a store this host cannot read: every old sector erased first
        (ProvisionRequest(operator_names=MANY, speed_lim_mm_s=600),
         ProvisionRequest(operator_names=("alice",)), True),
    ],
    ids=["64-to-1-operators", "1-to-64-operators", "rotate", "keys-lost"],
)  # fmt: skip
def test_every_cut_of_an_encrypted_store_boots_old_new_or_interrupted(
    tmp_path: Path, first: ProvisionRequest, second: ProvisionRequest, lose_keys: bool,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = replay_encrypted(tmp_path, first, second, seed=7, lose_keys=lose_keys)
    with capsys.disabled():
        print(f"\nencrypted: {out}")
    assert out.tried > 300
    assert out.new > 0 and out.interrupted > 0
    # with the board's keys kept, a cut before the first erase boots the old store; with new
    # keys the old store cannot be read any more (it boots unprovisioned, never mixed)
    assert (out.old > 0) != lose_keys


def test_encrypted_writes_erase_the_old_commit_first_and_write_the_new_one_last(
    tmp_path: Path,
) -> None:
    """The commit record is found in the plaintext (its key is ciphertext on flash); a store
    this host cannot decrypt has every written sector erased before anything new lands."""
    creds = {"encrypt": True, "credentials_out": tmp_path / "robot.json", "force": True}
    board = EncRecordingBoard()
    provision_board(board, ProvisionRequest(operator_names=MANY, **creds))  # type: ignore[arg-type]
    keys = read_keys_file(tmp_path / "robot-nvs-keys.bin")
    old_commit = commit_sectors(decrypt_partition(board.nvs(), keys))
    assert old_commit and commit_sectors(board.nvs()) == []  # not visible in the ciphertext
    board.recorded.clear()
    provision_board(board, ProvisionRequest(operator_names=("alice",), **creds))  # type: ignore[arg-type]
    (erase, body, commit) = board.recorded
    assert erase == (old_commit[0] * SECTOR, b"\xff" * SECTOR)
    assert body[1][commit[0] : commit[0] + SECTOR] == b"\xff" * SECTOR
    assert [commit[0] // SECTOR] == commit_sectors(decrypt_partition(board.nvs(), keys))
    # keys lost: every non-blank old sector is erased first
    before = board.nvs()
    (tmp_path / "robot-nvs-keys.bin").unlink()
    board.recorded.clear()
    provision_board(board, ProvisionRequest(**creds))  # type: ignore[arg-type]
    used = [s for s in range(DEFAULT_NVS_SIZE // SECTOR)
            if before[s * SECTOR : (s + 1) * SECTOR] != b"\xff" * SECTOR]
    erases = [(o // SECTOR) for o, d in board.recorded if d == b"\xff" * SECTOR]
    assert erases[: len(used)] == used
