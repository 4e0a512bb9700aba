"""A bench's two firmware builds: the board target's image keys and rig-bench.toml [images],
the image:plaintext capability, and the plaintext build flashed through the as-board
emulator's ROM port and the production build (with the board's own NVS) flashed back."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import emulators
import pytest
from emulators import provisioned_rehearsal

from firmware_ref.config import DEFAULT_CONFIG
from firmware_ref.partitions import DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE
from rig.bench_host.rehearsal import BoardRehearsal
from rig.bench_images import BenchImageError, PlaintextBuild, load_image
from rig.firmware_image import build_app_image
from rig.target import (
    PLAINTEXT_IMAGE,
    BoardTarget,
    TargetError,
    board_spec_from_file,
    parse_board_spec,
)


def until(cond: Callable[[], bool], timeout_s: float = 60.0, what: str = "") -> None:
    emulators.until(cond, timeout_s, what)


def test_board_spec_names_the_images_and_the_capability_needs_both_and_a_rom_port() -> None:
    base = "uart=/dev/ttyUSB0,host=10.0.0.2"
    both = ",plain_image=/b/robot-plain.bin,prod_image=/b/robot.bin"
    target = BoardTarget(parse_board_spec(base + ",rom=/dev/ttyUSB0" + both))
    assert PLAINTEXT_IMAGE in target.capabilities
    assert target.images == (Path("/b/robot-plain.bin"), Path("/b/robot.bin"))
    for spec in (base + both,  # no ROM port to flash through
                 base + ",rom=/dev/ttyUSB0,plain_image=/b/robot-plain.bin"):  # no way back
        lacking = BoardTarget(parse_board_spec(spec))
        assert PLAINTEXT_IMAGE not in lacking.capabilities and lacking.images is None


def test_bench_file_images_are_relative_to_the_file(tmp_path: Path) -> None:
    bench = tmp_path / "rig-bench.toml"
    bench.write_text('[board]\nuart = "/dev/ttyUSB0"\nrom = "/dev/ttyUSB0"\nhost = "10.0.0.2"\n'
                     '[images]\nplaintext = "fw/robot-plain.bin"\nproduction = "fw/robot.bin"\n')
    target = BoardTarget(parse_board_spec(board_spec_from_file(bench).removeprefix("board:")))
    assert target.images == (tmp_path / "fw/robot-plain.bin", tmp_path / "fw/robot.bin")
    bench.write_text('[board]\nuart = "u"\nhost = "h"\n[images]\nplain = "x.bin"\n')
    with pytest.raises(TargetError, match=r"\[images\] takes plaintext and production"):
        board_spec_from_file(bench)


def test_bench_images_are_checked_for_the_option_they_must_have(tmp_path: Path) -> None:
    prod = tmp_path / "robot.bin"
    prod.write_bytes(build_app_image(DEFAULT_CONFIG))
    assert load_image(prod, plaintext=False)
    with pytest.raises(BenchImageError, match="not built with CONFIG_ROBOT_ALLOW_PLAINTEXT"):
        load_image(prod, plaintext=True)
    with pytest.raises(BenchImageError, match="cannot read"):
        load_image(tmp_path / "missing.bin", plaintext=True)
    prod.write_bytes(b"\xe9" + prod.read_bytes()[1:-3])  # cut short
    with pytest.raises(BenchImageError, match=r"robot\.bin"):
        load_image(prod, plaintext=False)


@pytest.fixture(scope="module")
def rehearsal(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[BoardRehearsal, Path]]:
    tmp = tmp_path_factory.mktemp("swap")
    with provisioned_rehearsal(tmp, ("alice",), boot_timeout_s=60.0) as pair:
        yield pair


def test_as_board_names_both_images_and_has_the_capability(
        rehearsal: tuple[BoardRehearsal, Path]) -> None:
    r, _ = rehearsal
    target = BoardTarget(parse_board_spec(r.ready()["board_target"].removeprefix("board:")))
    try:
        assert PLAINTEXT_IMAGE in target.capabilities
        assert target.images is not None
        plain, prod = target.images
        assert plain.parent == prod.parent == r.board.state.path
        assert plain.stat().st_mode & 0o077 == 0
        assert load_image(plain, plaintext=True) and load_image(prod, plaintext=False)
    finally:
        target.close()


def test_plaintext_build_flashed_and_the_production_build_restored(
        rehearsal: tuple[BoardRehearsal, Path]) -> None:
    r, _ = rehearsal
    board = r.board
    target = BoardTarget(parse_board_spec(r.ready()["board_target"].removeprefix("board:")))
    assert target.images is not None
    with board.lock:
        nvs_before = board.flash.read(DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE)
        production = board.app
    assert production is not None and not board.config.allow_plaintext_ctrl
    build = PlaintextBuild(str(target.info.rom), *target.images)
    build.flash()
    # the reset after esptool boots the plaintext build, with no allow-list (NVS erased)
    until(lambda: board.firmware is not None and board.config.allow_plaintext_ctrl,
          what="the plaintext build to boot")
    with board.lock:
        assert not board.settings.provisioned and board.settings.allowlist is None
    build.restore()
    until(lambda: board.firmware is not None and not board.config.allow_plaintext_ctrl
          and board.settings.provisioned, what="the production build to boot provisioned")
    with board.lock:
        assert board.app is not None and board.app.sha256 == production.sha256
        assert list(board.settings.allowlist or ()) == ["op-alice"]
        # the NVS is the board's own again, byte for byte (its keys: never written to a file)
        assert board.flash.read(DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE) == nvs_before
    build.restore()  # a second restore (a teardown after a failed one) changes nothing
    target.close()
