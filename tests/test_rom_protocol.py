"""The ROM loader core fed byte strings: ROM and stub commands, error codes, flash effects."""

from __future__ import annotations

import hashlib
import struct
import zlib

from rom_wire import MAC, STUB_ENTRY, Host, parse_reply, request, xor_checksum

from rig.rom import protocol as p
from rig.rom.chip import EfuseBlock, jedec_id_for
from rig.rom.protocol import (
    CommandFailed,
    FlashErased,
    ProtocolError,
    RamCodeStarted,
    Reset,
    RomLoader,
    RunUserCode,
    StubStarted,
    checksum,
)
from rig.rom.slip import encode
from rig.sim.flash import MemoryFlash

SYNC = p.SYNC_PAYLOAD


def test_sync_is_answered_eight_times_with_a_non_zero_value_from_the_rom() -> None:
    h = Host()
    frames = h.send_raw(request(p.SYNC, SYNC))
    assert len(frames) == 8
    replies = [parse_reply(f, stub=False) for f in frames]
    assert all(r.op == p.SYNC and r.ok and r.value != 0 for r in replies)
    assert all(r.status == b"\x00\x00\x00\x00" for r in replies)


def test_sync_with_a_wrong_payload_is_an_invalid_message() -> None:
    r = Host().call(p.SYNC, SYNC[:-1] + b"\x54")
    assert not r.ok and r.code == 0x05


def test_read_reg_gives_the_mac_words_esptool_decodes() -> None:
    h = Host()
    mac0 = h.read_reg(0x60007044)
    mac1 = h.read_reg(0x60007048)
    assert struct.pack(">II", mac1, mac0)[2:] == MAC
    assert (mac1, mac0) == (0x0000AABB, 0xCCDDEEFE)


def test_chip_revision_and_security_info_say_esp32s3_v0_2_without_security() -> None:
    h = Host()
    word3 = h.read_reg(0x60007044 + 12)
    word5 = h.read_reg(0x60007044 + 20)
    minor = (((word5 >> 23) & 1) << 3) | ((word3 >> 18) & 7)
    major = (word5 >> 24) & 3
    assert (major, minor) == (0, 2)
    r = h.call(p.GET_SECURITY_INFO)
    assert r.ok and len(r.data) == 20
    flags, crypt_cnt, *_purposes, chip_id, _api = struct.unpack("<IB7BII", r.data)
    assert flags == 0 and crypt_cnt == 0 and chip_id == 9


def test_bad_checksum_gets_rom_error_7_and_changes_nothing() -> None:
    h = Host()
    h.attach()
    assert h.call(p.FLASH_BEGIN, struct.pack("<IIIII", 0x400, 1, 0x400, 0x9000, 0)).ok
    payload = b"\x00" * 0x400
    r = h.call_block(p.FLASH_DATA, 0, payload, chk=xor_checksum(payload) ^ 0x01)
    assert not r.ok and r.status == bytes([1, 0x07, 0, 0])
    assert h.flash.read(0x9000, 0x400) == b"\xff" * 0x400
    failed = [e for e in h.events if isinstance(e, CommandFailed)]
    assert failed and failed[-1].failure is p.Failure.BAD_CHECKSUM
    assert "checksum" in str(failed[-1])


def test_unknown_opcode_gets_invalid_message_status_from_rom_and_not_implemented_from_stub() -> (
    None
):
    h = Host()
    r = h.call(0x55, b"\x01\x02")
    assert r.op == 0x55 and not r.ok and r.code == 0x05
    h.start_stub()
    r = h.call(0x55)
    assert not r.ok and r.status == b"\xff\x00"
    # READ_FLASH_SLOW is ROM-only; the stub has READ_FLASH instead.
    assert h.call(p.READ_FLASH_SLOW, struct.pack("<II", 0, 16)).code == 0xFF


def test_length_field_that_disagrees_with_the_frame_is_an_invalid_message() -> None:
    h = Host()
    wire = encode(struct.pack("<BBHI", 0, p.READ_REG, 8, 0) + b"\x44\x70\x00\x60")
    (frame,) = h.send_raw(wire)
    r = parse_reply(frame, stub=False)
    assert r.op == p.READ_REG and r.code == 0x05


def test_frames_that_are_not_requests_are_dropped_with_a_protocol_error() -> None:
    h = Host()
    assert h.send_raw(encode(b"\x01\x08\x00\x00\x00\x00\x00\x00")) == []
    assert h.send_raw(encode(b"\x00\x08")) == []
    assert h.send_raw(b"\xc0\xdb\x01\xc0") == []
    assert [type(e) for e in h.events] == [ProtocolError] * 3


def test_rom_flash_write_spanning_blocks_erases_first_and_pads_the_last_block() -> None:
    h = Host()
    h.flash.write(0x9000, b"\x00" * 0x1000)  # stale zeros: only an erase can bring back 1s
    h.attach()
    image = bytes(range(256)) * 10  # 2560 bytes: 3 blocks of 0x400, the last one padded
    assert h.call(p.FLASH_BEGIN, struct.pack("<IIIII", len(image), 3, 0x400, 0x9000, 0)).ok
    assert FlashErased(0x9000, 0x1000) in h.events
    for seq in range(3):
        chunk = image[seq * 0x400 : (seq + 1) * 0x400]
        chunk += b"\xff" * (0x400 - len(chunk))
        assert h.call_block(p.FLASH_DATA, seq, chunk).ok
    assert h.flash.read(0x9000, len(image)) == image
    assert h.flash.read(0x9000 + len(image), 0x1000 - len(image)) == b"\xff" * (
        0x1000 - len(image)
    )
    r = h.call(p.SPI_FLASH_MD5, struct.pack("<IIII", 0x9000, len(image), 0, 0))
    assert r.ok and r.data == hashlib.md5(image).hexdigest().encode()


def test_rom_flash_data_out_of_sequence_is_refused_but_a_resend_is_accepted() -> None:
    h = Host()
    h.attach()
    assert h.call(p.FLASH_BEGIN, struct.pack("<IIIII", 0x800, 2, 0x400, 0x10000, 0)).ok
    block = b"\x5a" * 0x400
    assert not h.call_block(p.FLASH_DATA, 1, block).ok
    assert h.call_block(p.FLASH_DATA, 0, block).ok
    assert h.call_block(p.FLASH_DATA, 0, block).ok  # esptool's retry after a lost reply
    assert h.call_block(p.FLASH_DATA, 1, block).ok
    assert not h.call_block(p.FLASH_DATA, 2, block).ok  # past the announced block count
    assert h.flash.read(0x10000, 0x800) == block * 2


def test_rom_needs_spi_attach_and_keeps_to_its_2mb_default_until_set_params() -> None:
    h = Host()
    r = h.call(p.READ_FLASH_SLOW, struct.pack("<II", 0, 16))
    assert not r.ok and r.code == 0x09
    assert h.call(p.SPI_ATTACH, b"\x00" * 8).ok
    r = h.call(p.READ_FLASH_SLOW, struct.pack("<II", 0x300000, 16))
    assert not r.ok and r.code == 0x09
    params = struct.pack("<IIIIII", 0, 4 << 20, 0x10000, 0x1000, 0x100, 0xFFFF)
    assert h.call(p.SPI_SET_PARAMS, params).ok
    h.flash.write(0x300000, b"hello")
    r = h.call(p.READ_FLASH_SLOW, struct.pack("<II", 0x300000, 5))
    assert r.ok and len(r.data) == 64 and r.data[:5] == b"hello"
    assert h.call(p.READ_FLASH_SLOW, struct.pack("<II", 0, 65)).code == 0x0A


def test_rom_compressed_write_inflates_into_flash() -> None:
    h = Host()
    h.attach()
    image = b"NVS!" * 3000 + bytes(range(200))
    packed = zlib.compress(image, 9)
    blocks = [packed[i : i + 0x400] for i in range(0, len(packed), 0x400)]
    rounded = -(-len(image) // 0x400) * 0x400
    begin = struct.pack("<IIIII", rounded, len(blocks), 0x400, 0x20000, 0)
    assert h.call(p.FLASH_DEFL_BEGIN, begin).ok
    for seq, b in enumerate(blocks):
        assert h.call_block(p.FLASH_DEFL_DATA, seq, b).ok
    assert h.flash.read(0x20000, len(image)) == image


def test_deflate_garbage_and_too_much_data_are_refused() -> None:
    h = Host()
    h.attach()
    assert h.call(p.FLASH_DEFL_BEGIN, struct.pack("<IIIII", 0x400, 1, 0x400, 0x9000, 0)).ok
    r = h.call_block(p.FLASH_DEFL_DATA, 0, b"\x00garbage")
    assert not r.ok and r.code == 0x0B
    bomb = zlib.compress(b"\x00" * 0x10000)
    assert h.call(p.FLASH_DEFL_BEGIN, struct.pack("<IIIII", 0x400, 1, 0x400, 0x9000, 0)).ok
    r = h.call_block(p.FLASH_DEFL_DATA, 0, bomb)
    assert not r.ok
    assert any(isinstance(e, CommandFailed) and e.failure is p.Failure.TOO_MUCH_DATA
               for e in h.events)


def test_flash_data_without_begin_and_encrypted_writes_are_refused() -> None:
    h = Host()
    h.attach()
    assert h.call_block(p.FLASH_DATA, 0, b"\x00" * 0x400).code == 0x06
    assert h.call(p.FLASH_BEGIN, struct.pack("<IIIII", 0x400, 1, 0x400, 0x9000, 1)).code == 0x01
    assert h.call(p.FLASH_BEGIN, struct.pack("<IIIII", 0x400, 1, 0x400, 0x9001, 0)).code == 0x01


def test_spi_user_commands_answer_jedec_id_and_sfdp() -> None:
    h = Host(flash_size=8 << 20)
    base = 0x60002000

    def spi(opcode: int, miso_bits: int, addr: int | None = None) -> int:
        flags = (1 << 31) | (1 << 28) | ((1 << 30) if addr is not None else 0)
        h.write_reg(base + 0x28, miso_bits - 1)
        h.write_reg(base + 0x18, flags)
        h.write_reg(base + 0x20, (7 << 28) | opcode)
        if addr is not None:
            h.write_reg(base + 0x04, addr)
        h.write_reg(base + 0x58, 0)
        h.write_reg(base + 0x00, 1 << 18)
        assert h.read_reg(base) & (1 << 18) == 0
        return h.read_reg(base + 0x58)

    assert spi(0x9F, 24) == jedec_id_for(8 << 20) == 0x1740EF
    assert spi(0x5A, 32, addr=0) == 0x50444653
    assert spi(0x5A, 8, addr=0x10) != 0x20  # not XMC: no recovery sequence
    density = spi(0x5A, 32, addr=0x34)
    assert density + 1 == (8 << 20) * 8


def test_unmapped_register_reads_are_errors_not_crashes() -> None:
    r = Host().call(p.READ_REG, struct.pack("<I", 0x12345678))
    assert not r.ok and r.code == 0x01


def test_hard_reset_register_write_resets_the_board() -> None:
    h = Host()
    h.start_stub()
    r = h.write_reg(0x6000812C, 0, mask=1)
    assert r.ok
    assert Reset("hard-reset") in h.events and Reset("hard-reset").boots_app
    assert not h.stub  # back in the ROM


def test_rom_soft_reset_runs_user_code() -> None:
    h = Host()
    h.attach()
    assert h.call(p.FLASH_BEGIN, struct.pack("<IIIII", 0, 0, 0x400, 0, 0)).ok
    assert h.call(p.FLASH_END, struct.pack("<I", 1)).ok
    assert isinstance(h.events[-1], RunUserCode)


def test_stub_start_speaks_the_stub_protocol_and_leaves_it_on_flash_end_reboot() -> None:
    h = Host()
    h.start_stub()
    assert StubStarted(STUB_ENTRY) in h.events
    frames = h.send_raw(request(p.SYNC, SYNC))
    assert len(frames) == 8 and all(parse_reply(f, True).value == 0 for f in frames)
    r = h.call(p.READ_REG, struct.pack("<I", 0x60007044))
    assert r.status == b"\x00\x00" and r.value == 0xCCDDEEFE
    # esptool --after no-reset with the stub: FLASH_BEGIN(0,0) + FLASH_END(reboot)
    assert h.call(p.FLASH_BEGIN, struct.pack("<IIIII", 0, 0, 0x4000, 0, 0)).ok
    assert h.call(p.FLASH_END, struct.pack("<I", 0)).ok
    assert h.events[-1] == Reset("software-reset") and not h.events[-1].boots_app
    assert not h.stub


def test_stub_write_erases_as_it_goes_and_md5_is_raw() -> None:
    h = Host()
    h.start_stub()
    h.flash.write(0x9000, b"\x00" * 0x3000)
    image = bytes(range(251)) * 100  # 25100 bytes, not a multiple of anything
    blocks = -(-len(image) // 0x4000)
    assert h.call(p.FLASH_BEGIN, struct.pack("<IIIII", len(image), blocks, 0x4000, 0x9000, 0)).ok
    assert not [e for e in h.events if isinstance(e, FlashErased)]
    chunk0 = image[:0x4000]
    assert h.call_block(p.FLASH_DATA, 0, chunk0).ok
    assert [e for e in h.events if isinstance(e, FlashErased)] == [FlashErased(0x9000, 0x4000)]
    last = image[0x4000:] + b"\xff" * (0x8000 - len(image))
    assert h.call_block(p.FLASH_DATA, 1, last).ok
    assert h.call(p.FLASH_END, struct.pack("<I", 1)).ok
    assert h.flash.read(0x9000, len(image)) == image
    r = h.call(p.SPI_FLASH_MD5, struct.pack("<IIII", 0x9000, len(image), 0, 0))
    assert r.ok and r.data == hashlib.md5(image).digest()


def test_stub_flash_end_before_all_data_is_not_enough_data() -> None:
    h = Host()
    h.start_stub()
    assert h.call(p.FLASH_BEGIN, struct.pack("<IIIII", 0x5000, 2, 0x4000, 0x9000, 0)).ok
    assert h.call_block(p.FLASH_DATA, 0, b"\x11" * 0x4000).ok
    r = h.call(p.FLASH_END, struct.pack("<I", 1))
    assert not r.ok and r.status == b"\xc8\x00"


def test_stub_read_flash_streams_in_a_window_and_ends_with_md5() -> None:
    h = Host()
    h.start_stub()
    data = bytes((i * 7) & 0xFF for i in range(0x5800))
    h.flash.write(0x1000, data)
    wire = request(p.READ_FLASH, struct.pack("<IIII", 0x1000, len(data), 0x1000, 2))
    frames = h.send_raw(wire)
    assert parse_reply(frames[0], stub=True).ok
    received = b"".join(frames[1:])
    assert len(frames) == 3  # the reply plus a window of two packets
    digests = []
    while len(received) < len(data) or not digests:
        more = h.send_raw(encode(struct.pack("<I", len(received))))
        assert more, "each ack must bring more data or the digest"
        for f in more:
            if len(received) < len(data):
                assert len(f) == min(0x1000, len(data) - len(received))
                received += f
            else:
                digests.append(f)
    assert received == data
    assert digests == [hashlib.md5(data).digest()]
    # the stream is over: a stray ack is not a command and gets no answer
    assert h.send_raw(encode(struct.pack("<I", len(received)))) == []


def test_stub_erase_region_and_erase_flash() -> None:
    h = Host(flash_size=1 << 20)
    h.start_stub()
    h.flash.write(0x9000, b"\x00" * 0x2000)
    assert h.call(p.ERASE_REGION, struct.pack("<II", 0x9000, 0x1001)).status == b"\xc0\x00"
    assert h.call(p.ERASE_REGION, struct.pack("<II", 0x9000, 0x1000)).ok
    assert h.flash.read(0x9000, 0x2000) == b"\xff" * 0x1000 + b"\x00" * 0x1000
    assert h.call(p.ERASE_FLASH).ok
    assert h.flash.read(0, 1 << 20) == b"\xff" * (1 << 20)


def test_ram_code_that_is_not_the_stub_is_not_run() -> None:
    h = Host()
    assert h.call(p.MEM_BEGIN, struct.pack("<IIII", 4, 1, 0x800, 0x3FC90000)).ok
    assert h.call_block(p.MEM_DATA, 0, b"\x01\x02\x03\x04").ok
    assert h.read_reg(0x3FC90000) == 0x04030201
    frames = h.send_raw(request(p.MEM_END, struct.pack("<II", 0, 0x3FC90000)))
    assert len(frames) == 1 and not h.stub
    assert RamCodeStarted(0x3FC90000) in h.events
    r = h.call(p.MEM_BEGIN, struct.pack("<IIII", 16, 1, 0x800, 0x10))
    assert not r.ok and r.code == 0x0F


def test_connection_made_forgets_a_half_frame_but_not_the_stub() -> None:
    h = Host()
    h.start_stub()
    h.loader.receive_data(b"\xc0\x00\x0a\x04")
    h.loader.connection_made()
    assert h.stub
    assert h.read_reg(0x60007048) == 0xAABB


def test_change_baudrate_is_acknowledged_and_reported() -> None:
    h = Host()
    assert h.call(p.CHANGE_BAUDRATE, struct.pack("<II", 921600, 0)).ok
    assert h.loader.baud == 921600
    assert h.call(p.CHANGE_BAUDRATE, struct.pack("<II", 0, 0)).code == 0x01


def test_checksum_matches_the_byte_by_byte_definition() -> None:
    for n in (0, 1, 7, 8, 9, 1023, 0x4000):
        data = bytes((i * 31 + n) & 0xFF for i in range(n))
        assert checksum(data) == xor_checksum(data)


def test_loader_works_on_any_flash_and_efuse() -> None:
    loader = RomLoader(MemoryFlash(1 << 20), EfuseBlock(MAC, chip_revision=(1, 1)))
    h = Host(loader)
    word5 = h.read_reg(0x60007044 + 20)
    assert (word5 >> 24) & 3 == 1
