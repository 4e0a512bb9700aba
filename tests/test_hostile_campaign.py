"""A scaled-down replay of the hostile-input campaign against ONE running `rig emulate`
(loopback only, bounded in count): random and mutated DTLS datagrams, keyless peers that
complete the cookie exchange, plaintext datagrams, the bench lines that used to kill the
bench API, a connection flood and a client that never reads, idle connections, ROM garbage
and unread stub READ_FLASH requests, portal junk and DNS junk. Afterwards the emulator is
alive, every port serves (a DTLS handshake and a command, the real esptool's read-mac, the
portal page, a bench API op), nothing the junk asked for happened, and RSS stays bounded."""

from __future__ import annotations

import contextlib
import os
import random
import socket
import struct
from pathlib import Path

import pytest
from hostile_emulator import Emulator, probe_all, settle, spawn, until
from mbedtls import tls
from mbedtls.exceptions import TLSError
from rom_wire import request

from firmware_ref.net import control_proto as cp
from firmware_ref.net.dtls_server import DTLS_CIPHERS
from rig.emulator.bench_api import MAX_CLIENTS
from rig.rom import protocol as p
from rig.rom.server import esptool_stub_entries

pytestmark = pytest.mark.slow

# RSS may grow by allocator slack and caches, never by what hostile input asked to queue
# (20 unread 4 MB READ_FLASH answers used to add 80 MB).
RSS_GROWTH_LIMIT_KB = 40 * 1024


def _udp(port: int, datagrams: list[bytes]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for data in datagrams:
            with contextlib.suppress(OSError):
                sock.sendto(data, ("127.0.0.1", port))


def _client_hello() -> bytes:
    conf = tls.DTLSConfiguration(
        ciphers=DTLS_CIPHERS, pre_shared_key=("flood", os.urandom(16)),
        validate_certificates=False,
        lowest_supported_version=tls.DTLSVersion.DTLSv1_2,
        highest_supported_version=tls.DTLSVersion.DTLSv1_2,
    )
    buffer = tls.ClientContext(conf).wrap_buffers(None)
    for _ in range(3):
        with contextlib.suppress(tls.WantReadError, tls.WantWriteError):
            buffer.do_handshake()
    data = bytes(buffer.peek_outgoing(65536))
    assert data
    return data


def _mutate(rng: random.Random, data: bytes) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randrange(1, 8)):
        out[rng.randrange(len(out))] = rng.randrange(256)
    if rng.random() < 0.3:
        del out[rng.randrange(len(out)):]
    return bytes(out) or b"\x16"


def _keyless_half_open(port: int) -> socket.socket:
    """A peer without any key that answers the cookie and then goes quiet."""
    conf = tls.DTLSConfiguration(
        ciphers=DTLS_CIPHERS, pre_shared_key=("intruder", os.urandom(16)),
        validate_certificates=False,
        lowest_supported_version=tls.DTLSVersion.DTLSv1_2,
        highest_supported_version=tls.DTLSVersion.DTLSv1_2,
    )
    buffer = tls.ClientContext(conf).wrap_buffers(None)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(5)
    with contextlib.suppress(OSError, TLSError):
        for _ in range(2):  # ClientHello -> HelloVerifyRequest; ClientHello + cookie -> flight
            for _ in range(3):
                with contextlib.suppress(tls.WantReadError, tls.WantWriteError):
                    buffer.do_handshake()
            data = bytes(buffer.peek_outgoing(65536))
            buffer.consume_outgoing(len(data))
            sock.sendto(data, ("127.0.0.1", port))
            buffer.receive_from_network(sock.recv(65536))
    return sock


def dtls_campaign(emu: Emulator, rng: random.Random) -> None:
    port = int(emu.ready["dtls_port"])
    hello = _client_hello()
    _udp(port, [rng.randbytes(rng.randrange(1, 1600)) for _ in range(300)])
    _udp(port, [_mutate(rng, hello) for _ in range(300)])
    _udp(port, [b"\x17\xfe\xfd" + rng.randbytes(rng.randrange(10, 200)) for _ in range(100)])
    holders = [_keyless_half_open(port) for _ in range(8)]
    for sock in holders:
        sock.close()


def plaintext_campaign(emu: Emulator, rng: random.Random) -> None:
    good = cp.encode(cp.Velocity(1, 1.0, 0.0, 0.0))
    datagrams = [rng.randbytes(rng.randrange(1, 400)) for _ in range(200)]
    datagrams += [good[:n] for n in range(1, len(good))] + [good + b"\x00" * 600]
    _udp(int(emu.ready["command_port"]), datagrams)


def _raw(emu: Emulator, payload: bytes) -> bytes:
    with socket.create_connection(emu.addr("control"), timeout=30) as sock:
        sock.sendall(payload)
        sock.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
    return data


def bench_campaign(emu: Emulator, rng: random.Random) -> None:
    assert b"nested too deeply" in _raw(emu, b"[" * 50_000 + b"\n")
    assert b"not JSON" in _raw(emu, b'{"id": ' + b"1" * 5000 + b', "op": "hello"}\n')
    tail = _raw(emu, b" " * 200_000 + b'{"id": 1, "op": "estop", "args": {"action": "press"}}\n')
    assert b"longer than" in tail and b"button_pressed" not in tail
    junk = b"".join(rng.randbytes(rng.randrange(0, 300)).replace(b"\n", b"") + b"\n"
                    for _ in range(100))
    _raw(emu, junk)
    # a connection flood past the cap, and a client that asks and never reads
    flood = []
    for _ in range(MAX_CLIENTS + 8):
        with contextlib.suppress(OSError):
            flood.append(socket.create_connection(emu.addr("control"), timeout=5))
    lazy = socket.create_connection(emu.addr("control"), timeout=5)
    with contextlib.suppress(OSError):
        lazy.sendall(b'{"op": "events"}\n{"op": "counters"}\n' * 200)
    for sock in flood:
        sock.close()
    lazy.close()


def idle_connections(emu: Emulator) -> None:
    idle = []
    for key, count in (("control", 20), ("portal", 20), ("rom", 2)):
        for _ in range(count):
            with contextlib.suppress(OSError):
                idle.append(socket.create_connection(emu.addr(key), timeout=5))
    for sock in idle:
        sock.close()


def _slip(payload: bytes) -> bytes:
    return b"\xc0" + payload.replace(b"\xdb", b"\xdb\xdd").replace(b"\xc0", b"\xdb\xdc") + b"\xc0"


def rom_campaign(emu: Emulator, rng: random.Random) -> int:
    """Garbage frames, then a stub session asking 20 x 4 MB of READ_FLASH it never reads.
    Returns the RSS growth (KB) seen while those reads were pending."""
    with socket.create_connection(emu.addr("rom"), timeout=30) as sock:
        for _ in range(300):
            frame = rng.randbytes(rng.randrange(0, 64))
            sock.sendall(_slip(frame) if rng.random() < 0.7 else frame)
        sock.sendall(request(p.SYNC, b"\x00" * 36))
    rss_before = emu.rss_kb()
    entries = sorted(esptool_stub_entries())
    assert entries, "esptool ships a flasher stub"
    with socket.create_connection(emu.addr("rom"), timeout=30) as sock:
        image = b"\x00" * 0x900
        sock.sendall(request(p.MEM_BEGIN, struct.pack("<IIII", len(image), 2, 0x800,
                                                      0x40380000)))
        for seq in range(2):
            chunk = image[seq * 0x800 : (seq + 1) * 0x800]
            body = struct.pack("<IIII", len(chunk), seq, 0, 0) + chunk
            chk = 0xEF
            for b in chunk:
                chk ^= b
            sock.sendall(request(p.MEM_DATA, body, chk))
        sock.sendall(request(p.MEM_END, struct.pack("<II", 0, entries[0])))
        read_4mb = request(p.READ_FLASH, struct.pack("<IIII", 0, 4 << 20, 0x4000, 256))
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        for _ in range(20):
            with contextlib.suppress(OSError):
                sock.sendall(read_4mb)
        with emu.bench() as bench:
            until(lambda: bench.call("status")["download_mode"], what="download mode")
            grown = emu.rss_kb() - rss_before
    return grown


def portal_campaign(emu: Emulator, rng: random.Random) -> None:
    requests = [
        rng.randbytes(rng.randrange(1, 2000)) for _ in range(20)
    ] + [
        b"GET / HTTP/1.1\r\nHost: " + b"a" * 20000 + b"\r\n\r\n",
        b"POST /connect HTTP/1.1\r\nHost: portal\r\nContent-Length: 99999999\r\n\r\nx",
        b"BREW /pot HTTP/1.1\r\n\r\n",
        b"GET /" + b"%" * 5000 + b" HTTP/1.1\r\n\r\n",
        b"GET / HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n",
        b"GET / HTTP/1.1\r\nHost: portal\r\n",  # never finished
    ]
    for payload in requests:
        with contextlib.suppress(OSError), socket.create_connection(
            emu.addr("portal"), timeout=15
        ) as sock:
            sock.sendall(payload)
            sock.shutdown(socket.SHUT_WR)
            with contextlib.suppress(OSError):
                while sock.recv(65536):
                    pass


def dns_campaign(emu: Emulator, rng: random.Random) -> None:
    host, port = emu.addr("dns")
    datagrams = [rng.randbytes(rng.randrange(0, 600)) for _ in range(300)]
    # a header claiming many questions, with labels pointing at themselves
    datagrams.append(b"\x12\x34\x01\x00\xff\xff\x00\x00\x00\x00\x00\x00\xc0\x0c")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for data in datagrams:
            with contextlib.suppress(OSError):
                sock.sendto(data, (host, port))


def test_a_hostile_campaign_leaves_the_emulator_alive_and_every_port_serving(
    tmp_path: Path,
) -> None:
    emu = spawn(tmp_path)
    rng = random.Random(12)
    try:
        probe_all(emu)  # warm: every code path loaded once before RSS is measured
        settle(emu)
        rss_start = emu.rss_kb()
        with emu.bench() as bench:
            calls_before = bench.call("counters")["net"]["dispatch.target_calls"]
        dtls_campaign(emu, rng)
        plaintext_campaign(emu, rng)
        bench_campaign(emu, rng)
        with emu.bench() as bench:
            counters = bench.call("counters")
        assert counters["boots"] == 2  # nothing so far rebooted the board
        # no junk reached the firmware
        assert counters["net"]["dispatch.target_calls"] == calls_before
        idle_connections(emu)  # the idle ROM connections do reboot it (download mode)
        rom_growth = rom_campaign(emu, rng)
        portal_campaign(emu, rng)
        dns_campaign(emu, rng)
        assert emu.alive(), emu.stderr()
        settle(emu)
        with emu.bench() as bench:
            gt = bench.call("status")
        assert gt["button_pressed"] is False  # the over-long line's tail never ran
        assert gt["safety"]["state"] == "SAFETY_NORMAL"
        probe_all(emu)
        rss_end = emu.rss_kb()
        assert rom_growth < RSS_GROWTH_LIMIT_KB, f"RSS grew {rom_growth} KB on unread reads"
        assert rss_end - rss_start < RSS_GROWTH_LIMIT_KB, (
            f"RSS {rss_start} KB -> {rss_end} KB over the campaign"
        )
        err = emu.stderr()
        assert "Traceback" not in err and "the emulated board stopped" not in err, err[-3000:]
    finally:
        emu.stop()
    assert emu.process.returncode == 0
    print(f"\nRSS {rss_start} KB -> {rss_end} KB; during 20 unread READ_FLASH +{rom_growth} KB")
