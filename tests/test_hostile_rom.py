"""Hostile hosts on the ROM port: READ_FLASH requests whose answers are never read (memory
stays bounded: the stream is produced as the socket drains), a connection that idles for ever
(dropped after the idle timeout, the board boots its firmware), and accept() without a free
file descriptor (the listener backs off instead of ending the server)."""

from __future__ import annotations

import errno
import selectors
import socket
import struct
import time
from pathlib import Path
from typing import Any

import pytest
from rom_wire import Host, parse_frames, request

from rig.accept import GuardedListener
from rig.emulator.api_ops import make_handlers
from rig.emulator.bench_api import BenchClient
from rig.emulator.board import EmulatedBoard, EmulatorOptions, PortPlan
from rig.emulator.process import InProcessEmulator
from rig.rom import protocol as p
from rig.rom.chip import EfuseBlock
from rig.rom.protocol import RomLoader
from rig.rom.server import OUT_HIGH_WATER, RomServer
from rig.sim.flash import MemoryFlash

MAC = bytes.fromhex("AABBCCDDEEFE")


def _until(cond: Any, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.02)


def _stub_server(**kwargs: Any) -> RomServer:
    """A ROM server whose loader already runs the flasher stub (chip state outlives clients)."""
    loader = RomLoader(MemoryFlash(4 << 20), EfuseBlock(MAC), stub_entries=None)
    Host(loader).start_stub()
    server = RomServer(loader, **kwargs)
    server.start()
    return server


def _connect(server: RomServer) -> socket.socket:
    return socket.create_connection(("127.0.0.1", server.port), timeout=30)


def _sync_ok(sock: socket.socket) -> bool:
    sock.sendall(request(p.SYNC, p.SYNC_PAYLOAD))
    data = b""
    while data.count(b"\xc0") < 2 * p.SYNC_REPLIES:
        chunk = sock.recv(65536)
        if not chunk:
            return False
        data += chunk
    return len(parse_frames(data)) == p.SYNC_REPLIES


READ_4MB = request(p.READ_FLASH, struct.pack("<IIII", 0, 4 << 20, 0x4000, 256))


def test_unread_read_flash_requests_keep_the_servers_memory_bounded() -> None:
    server = _stub_server()
    try:
        with _connect(server) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16384)
            for _ in range(20):  # 20 x 24 bytes asking for 20 x 4 MB
                sock.sendall(READ_4MB)
            _until(lambda: server.max_queued_bytes > 0)
            # read 2 MB slowly: the server produces only as the socket drains
            got = 0
            while got < 2 << 20:
                chunk = sock.recv(16384)
                assert chunk
                got += len(chunk)
                assert server.queued_bytes <= OUT_HIGH_WATER + 64 * 1024
        assert server.max_queued_bytes <= OUT_HIGH_WATER + 64 * 1024
        assert server.failure is None
        with _connect(server) as again:
            assert _sync_ok(again)  # the next host is served normally
    finally:
        server.stop()


def test_an_idle_rom_client_is_dropped_after_the_idle_timeout() -> None:
    now = [1000.0]
    dropped: list[float] = []
    server = _stub_server(idle_timeout_s=30.0, clock=lambda: now[0])
    server.on_disconnect = lambda: dropped.append(now[0])
    try:
        with _connect(server) as sock:
            assert _sync_ok(sock)
            now[0] += 29.9
            assert _sync_ok(sock)  # traffic just inside the timeout: still served
            now[0] += 29.9
            assert _sync_ok(sock)
            assert dropped == [] and server.idle_drops == 0
            silent_from = now[0]
            now[0] += 30.5  # 30 s of silence (and a bit: float sums)

            def hung_up() -> bool:
                # the server may stamp its last send just after we moved the clock: keep
                # time moving until it has seen 30 s of silence
                now[0] += 0.5
                return dropped != []

            _until(hung_up)
            assert dropped[0] - silent_from >= 30.0
            assert sock.recv(1) == b""  # the server hung up
        assert server.idle_drops == 1
        with _connect(server) as again:  # and takes the next host
            assert _sync_ok(again)
    finally:
        server.stop()


def test_an_idle_rom_connection_releases_the_emulated_board_from_download_mode(
    tmp_path: Path,
) -> None:
    options = EmulatorOptions(
        state_dir=tmp_path / "state", mac="7C:DF:A1:00:00:45", ports=PortPlan.from_base(0),
        pace=False, rom_idle_timeout_s=1.0,
    )
    with InProcessEmulator(options) as emu, BenchClient(emu.ready["control"]) as bench:
        host, _, port = emu.ready["rom"].removeprefix("socket://").rpartition(":")
        with socket.create_connection((host, int(port)), timeout=30) as idle:
            _until(lambda: bench.call("status")["download_mode"])
            gt = bench.call("status")
            assert gt["rom_client"] is True and gt["rom_idle_timeout_s"] == 1.0
            assert gt["safety"] is None
            # nothing is sent: the board must boot its firmware again by itself
            _until(lambda: not bench.call("status")["download_mode"])
            gt = bench.call("status")
            assert gt["rom_client"] is False and gt["safety"] is not None
            assert gt["boots"] == 2
            assert idle.recv(1) == b""
        assert emu.board.rom is not None and emu.board.rom.idle_drops == 1


class _ExhaustedSocket:
    """A listening socket whose accept() finds the descriptor table full."""

    def __init__(self) -> None:
        self.real = socket.socket()
        self.calls = 0

    def accept(self) -> tuple[socket.socket, object]:
        self.calls += 1
        raise OSError(errno.EMFILE, "Too many open files")

    def fileno(self) -> int:
        return self.real.fileno()

    def close(self) -> None:
        self.real.close()


@pytest.mark.parametrize("code", [errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM])
def test_accept_without_a_free_descriptor_backs_off_and_comes_back(code: int) -> None:
    now = [0.0]
    sock = _ExhaustedSocket()
    sel = selectors.DefaultSelector()
    listener = GuardedListener(sock, sel, "accept", name="test", clock=lambda: now[0])  # type: ignore[arg-type]
    try:
        assert listener.accept() is None  # no exception escapes
        assert listener.paused and listener.exhausted == 1
        assert sock.real not in [k.fileobj for k in sel.get_map().values()] or not sel.get_map()
        assert listener.timeout(1.0) == pytest.approx(0.1)
        now[0] += 0.05
        listener.tick()
        assert listener.paused
        now[0] += 0.06
        listener.tick()
        assert not listener.paused and len(sel.get_map()) == 1  # listening again
    finally:
        listener.close()
        sel.close()


def test_a_rom_client_right_after_another_keeps_the_board_in_download_mode(
    tmp_path: Path,
) -> None:
    """The first client's disconnect queues "boot from flash"; a second client that opens the
    port before that job runs must find the board still in download mode, and stay there: the
    firmware (and its NVS cache) must not start under the new client's flash writes. Seen as
    a flake of the hostile campaign on a loaded runner."""
    board = EmulatedBoard(EmulatorOptions(
        state_dir=tmp_path / "state", mac="7C:DF:A1:00:00:45", ports=PortPlan.from_base(0),
        pace=False,
    ))
    board.start(make_handlers(board))
    try:
        with board.lock:  # the queued reboot cannot run until both clients have come and gone
            board._rom_connected()
            assert board.download_mode
            board._rom_disconnected()  # first client gone: the reboot is queued
            board._rom_connected()  # the next client opens the port before it runs
        board.executor.submit(lambda: None).result(timeout=30)  # the queued job has run
        with board.lock:
            assert board.download_mode
            assert board.firmware is None
        board._rom_disconnected()  # the second client goes: now the board boots
        board.executor.submit(lambda: None).result(timeout=30)
        with board.lock:
            assert not board.download_mode
            assert board.firmware is not None
    finally:
        board.stop()
