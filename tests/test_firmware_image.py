"""Firmware app images: the esptool format round trip, refusal of corrupt images by the
emulated ROM bootloader, and an image flashed with the real ``esptool write-flash`` through the
emulated ROM port being what the next boot runs."""

from __future__ import annotations

import logging
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from firmware_ref.config import DEFAULT_CONFIG
from rig.emulator.api_ops import make_handlers
from rig.emulator.board import EmulatedBoard, EmulatorError, EmulatorOptions, PortPlan
from rig.firmware_image import (
    APP_DESC_MAGIC,
    ImageError,
    app_partition,
    build_app_image,
    parse_app_image,
    read_app_image,
    sdkconfig_text,
    write_app_image,
)
from rig.sim.flash import MemoryFlash

PLAIN = DEFAULT_CONFIG.replace(allow_plaintext_ctrl=True)


def test_round_trip_keeps_every_option_and_the_descriptor() -> None:
    odd = PLAIN.replace(cmd_vel_timeout_us=512_345, authority_idle_timeout_us=7_000_000,
                        thermal_tau_s=3.25, test_hooks=True)
    data = build_app_image(odd, version="9.8.7")
    assert data[0] == 0xE9 and len(data) % 16 == 0
    app = parse_app_image(data + b"\xff" * 4096)  # the rest of the partition is erased
    assert app.config == odd
    assert (app.project_name, app.version, app.size) == ("robot", "9.8.7", len(data))
    # esp_app_desc_t opens the first segment (after the 24-byte header and 8-byte seg header)
    assert int.from_bytes(data[0x20:0x24], "little") == APP_DESC_MAGIC
    # Kconfig names where the value fits them, so the blob reads as a real sdkconfig
    text = sdkconfig_text(odd)
    assert "CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y" in text
    assert "CONFIG_ROBOT_AUTHORITY_IDLE_TIMEOUT_MS=7000" in text
    assert build_app_image(odd, version="9.8.7") == data  # reproducible


def test_esptools_own_image_info_accepts_the_image(tmp_path: Path) -> None:
    path = tmp_path / "robot-plain.bin"
    path.write_bytes(build_app_image(PLAIN))
    out = subprocess.run([sys.executable, "-m", "esptool", "--chip", "esp32s3", "image-info",
                          str(path)], capture_output=True, text=True, timeout=60,
                         stdin=subprocess.DEVNULL)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "(valid)" in out.stdout and "invalid" not in out.stdout.lower()
    assert "robot" in out.stdout  # esptool reads our esp_app_desc_t (Project name)


@pytest.mark.parametrize("where, expect", [
    (0, "magic byte"),  # header magic
    (0x40, "checksum"),  # a byte of the app descriptor: the XOR checksum no longer matches
    (-1, "SHA-256"),  # the appended digest itself
])
def test_corrupt_image_is_refused(where: int, expect: str) -> None:
    data = bytearray(build_app_image(PLAIN))
    data[where] ^= 0x01
    with pytest.raises(ImageError, match=expect):
        parse_app_image(bytes(data))


def test_blank_partition_and_foreign_images_are_refused() -> None:
    flash = MemoryFlash()
    from firmware_ref.partitions import write_partition_table

    write_partition_table(flash)
    with pytest.raises(ImageError, match="no app flashed"):
        read_app_image(flash)
    part = write_app_image(flash, build_app_image(PLAIN))
    assert (part.label, part.offset) == ("factory", 0x10000)
    assert read_app_image(flash).config == PLAIN
    assert app_partition(flash).offset == 0x10000


@pytest.fixture(scope="module")
def board(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmulatedBoard]:
    b = EmulatedBoard(EmulatorOptions(
        state_dir=tmp_path_factory.mktemp("img") / "state", mac="7C:DF:A1:00:00:51",
        ports=PortPlan.from_base(0), pace=False,
    ))
    b.start(make_handlers(b))
    try:
        yield b
    finally:
        b.stop()


def _settle(board: EmulatedBoard) -> None:
    board.executor.submit(lambda: None).result(timeout=60)


def _esptool(url: str, *args: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "esptool", "--chip", "esp32s3", "--port", url,
         "--before", "no-reset", "--after", "hard-reset", *args],
        capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_esptool_write_flash_of_an_image_is_what_the_next_boot_runs(
        board: EmulatedBoard, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    assert board.rom is not None
    assert not board.config.allow_plaintext_ctrl  # the command line's (production) build
    production = board.app
    assert production is not None
    path = tmp_path / "robot-plain.bin"
    path.write_bytes(build_app_image(PLAIN))
    _esptool(board.rom.url, "write-flash", "0x10000", str(path))
    _settle(board)
    with board.lock:
        assert board.firmware is not None and not board.download_mode
        assert board.config.allow_plaintext_ctrl and board.app is not None
        assert board.app.sha256 != production.sha256
        assert board.ready()["plaintext_ctrl"] is True
    assert any("new app image" in r.getMessage() and "plaintext control ON" in r.getMessage()
               for r in caplog.records)
    # a corrupt image: the ROM bootloader refuses it, says so, and no app runs
    bad = bytearray(build_app_image(DEFAULT_CONFIG))
    bad[0x40] ^= 0xFF
    path.write_bytes(bytes(bad))
    with caplog.at_level(logging.ERROR, logger="rig.emulator"):
        _esptool(board.rom.url, "write-flash", "0x10000", str(path))
        _settle(board)
    with board.lock:
        assert board.firmware is None and board.app is None
        assert "checksum" in board.boot_refusals[-1]
    assert any("boot refused" in r.getMessage() for r in caplog.records)
    board.power_cycle()  # a refused image stays refused across power cycles
    assert board.firmware is None
    # the production image back: it boots again with the option off
    write_app_image(board.flash, build_app_image(DEFAULT_CONFIG))
    board.power_cycle()
    with board.lock:
        assert board.firmware is not None and not board.config.allow_plaintext_ctrl


def test_an_invalid_start_image_is_a_clear_error(tmp_path: Path) -> None:
    bad = bytearray(build_app_image(DEFAULT_CONFIG))
    bad[-1] ^= 1
    board = EmulatedBoard(EmulatorOptions(state_dir=tmp_path / "s", app_image=bytes(bad),
                                          ports=PortPlan.from_base(0), pace=False))
    with pytest.raises(EmulatorError, match="SHA-256"):
        board.start(make_handlers(board))


def test_rig_image_build_info_and_emulate_refusal(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from rig.cli import cli

    sdk = tmp_path / "plain.cfg"
    sdk.write_text("CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y\n")
    out = tmp_path / "robot-plain.bin"
    built = CliRunner().invoke(cli, ["image", "build", "--sdkconfig", str(sdk), "-o", str(out)])
    assert built.exit_code == 0, built.output
    assert parse_app_image(out.read_bytes()).config == PLAIN
    info = CliRunner().invoke(cli, ["image", "info", str(out)])
    assert info.exit_code == 0 and "CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y" in info.output
    out.write_bytes(out.read_bytes()[:100])
    for args in (["image", "info", str(out)],
                 ["emulate", "--state-dir", str(tmp_path / "s"), "--app-image", str(out)]):
        refused = CliRunner().invoke(cli, args)
        assert refused.exit_code != 0
        assert f"{out}: cannot read the app image" in str(refused.exception)
    assert not (tmp_path / "s" / "flash.bin").exists()  # refused before the board existed
