import pytest

from firmware_ref.hal import Flash, FlashError
from rig.sim.flash import FileFlash, MemoryFlash, PowerCut


def test_write_only_clears_bits_and_erase_sets_ff() -> None:
    f = MemoryFlash(8192)
    f.write(0, b"\x0f\xf0\xff\xff")
    f.write(0, b"\xf3\x3f\xff\xff")
    assert f.read(0, 4) == b"\x03\x30\xff\xff"
    f.erase(0, 4096)
    assert f.read(0, 4) == b"\xff" * 4


def test_power_cut_applies_only_the_words_before_it() -> None:
    f = MemoryFlash(8192)
    f.fail_after(1)
    with pytest.raises(PowerCut):
        f.write(0, b"\x00" * 8)
    assert f.read(0, 8) == b"\x00" * 4 + b"\xff" * 4


def test_misaligned_erase_and_out_of_range_access_are_refused() -> None:
    f = MemoryFlash(8192)
    with pytest.raises(FlashError, match="aligned"):
        f.erase(100, 4096)
    with pytest.raises(FlashError, match="outside"):
        f.read(8190, 4)


def test_file_flash_persists(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "flash.bin"
    f = FileFlash(path, size=16 * 4096)
    assert isinstance(f, Flash)
    f.write(4096, b"abcd")
    f.close()
    g = FileFlash(path)
    assert g.size == 16 * 4096
    assert g.read(4096, 4) == b"abcd"
    g.close()
