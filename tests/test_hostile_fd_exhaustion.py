"""Out of file descriptors: a `rig emulate` run with a low RLIMIT_NOFILE (set in the child
only) is flooded with TCP connections on every listener until accept() fails with EMFILE.
Every listener backs off and carries on; once the flood lets go, every port serves again."""

from __future__ import annotations

import contextlib
import socket
from pathlib import Path

import pytest
from hostile_emulator import Emulator, probe_all, spawn, until

pytestmark = pytest.mark.slow

NOFILE = 64  # the emulator needs about 25 of its own


def _flood(emu: Emulator, key: str, count: int) -> list[socket.socket]:
    host, port = emu.addr(key)
    socks = []
    for _ in range(count):
        with contextlib.suppress(OSError):
            s = socket.create_connection((host, port), timeout=5)
            socks.append(s)
    return socks


def test_every_listener_survives_emfile_and_serves_again(tmp_path: Path) -> None:
    emu = spawn(tmp_path, nofile=NOFILE)
    flood: list[socket.socket] = []
    try:
        # the kernel completes these handshakes into the backlogs; the emulator's accepts
        # take descriptors until there are none left
        flood += _flood(emu, "control", 40)
        flood += _flood(emu, "portal", 40)
        until(lambda: emu.open_fds() >= NOFILE - 1, what="the descriptor table full")
        # the ROM port's accept meets EMFILE too (it used to end the emulator)
        rom_flood = _flood(emu, "rom", 3)
        rom_waiting = len(rom_flood)
        flood += rom_flood
        for s in flood[:5]:  # some activity while exhausted
            with contextlib.suppress(OSError):
                s.sendall(b'{"op": "hello"}\n')
        until(lambda: emu.stderr().count("backing off") >= 2, what="listeners backing off")
        assert "Too many open files" in emu.stderr()
        assert emu.alive(), emu.stderr()
        assert emu.open_fds() <= NOFILE
    finally:
        for s in flood:
            s.close()
    try:
        # descriptors free again: every listener picks up where it left off
        until(lambda: emu.open_fds() < NOFILE - 10, what="flood connections closed")
        with emu.bench() as bench:
            # the 3 ROM connections waiting in the backlog are taken one by one (each holds
            # the board in download mode until it is seen closed)
            def settled() -> bool:
                gt = bench.call("status")
                return bool(bench.call("counters")["rom_sessions"] == rom_waiting
                            and not gt["download_mode"])

            until(settled, what="the ROM backlog served")
        probe_all(emu)
        err = emu.stderr()
        assert "the emulated board stopped" not in err and "Traceback" not in err, err
    finally:
        emu.stop()
    assert emu.process.returncode == 0
