"""provision-keys batch end to end: the real esptool against three `rig rom-server`s, one of
them behind a link that drops in the middle of the NVS write; a re-run finishes it."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from provisioning import ledger
from provisioning.credentials import load_credentials

pytestmark = pytest.mark.slow

PROVISION = [sys.executable, "-c", "from provisioning.cli import main; main()"]
# a SLIP frame start, direction "request", command FLASH_DEFL_DATA (stub) or FLASH_DATA (ROM)
DATA_FRAMES = (b"\xc0\x00\x11", b"\xc0\x00\x03")


class DroppingLink:
    """A TCP relay to a ROM server that closes both ends when the client sends its
    ``drop_at``-th flash data frame (once; later connections pass through)."""

    def __init__(self, upstream: tuple[str, int], drop_at: int) -> None:
        self.upstream = upstream
        self.drop_at = drop_at
        self.dropped = threading.Event()
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(0.5)
        self.url = f"socket://127.0.0.1:{self.listener.getsockname()[1]}"
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._accept, daemon=True)
        self.thread.start()

    def _accept(self) -> None:
        while not self.stop.is_set():
            try:
                client, _ = self.listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            server = socket.create_connection(self.upstream, timeout=30)
            armed = not self.dropped.is_set()
            threading.Thread(target=self._pump, args=(client, server, armed), daemon=True).start()
            threading.Thread(target=self._pump, args=(server, client, False), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, armed: bool) -> None:
        seen, tail = 0, b""
        try:
            while data := src.recv(65536):
                if armed:
                    window = tail + data
                    seen += sum(window.count(f) for f in DATA_FRAMES)
                    tail = window[-2:]
                    if seen >= self.drop_at:
                        self.dropped.set()
                        break
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def close(self) -> None:
        self.stop.set()
        self.listener.close()
        self.thread.join(timeout=5)


@contextlib.contextmanager
def rom_servers(tmp_path: Path, n: int) -> Iterator[list[tuple[str, str, Path]]]:
    procs, out = [], []
    try:
        for i in range(n):
            flash = tmp_path / f"flash{i}.bin"
            mac = f"AA:BB:CC:10:00:{i:02X}"
            proc = subprocess.Popen(
                [sys.executable, "-m", "rig", "rom-server", "--flash", str(flash), "--mac", mac],
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
            )  # fmt: skip
            procs.append(proc)
            assert proc.stdout is not None
            line = proc.stdout.readline()
            assert line, "rig rom-server did not start"
            out.append((json.loads(line)["rom"], mac, flash))
        yield out
    finally:
        for proc in procs:
            proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()


def run(argv: list[str]) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    return subprocess.run(argv, capture_output=True, text=True, timeout=300, env=env)


def test_batch_of_three_with_one_link_dropped_mid_write_then_rerun(tmp_path: Path) -> None:
    led, creds = tmp_path / "ledger.jsonl", tmp_path / "creds"
    with rom_servers(tmp_path, 3) as boards:
        host, port = boards[2][0].removeprefix("socket://").rsplit(":", 1)
        # the second data frame: the store is being written, its commit record not yet
        link = DroppingLink((host, int(port)), drop_at=2)
        try:
            ports = [boards[0][0], boards[1][0], link.url]
            args = [*PROVISION, "batch", "--operator", "alice", "--ledger", str(led),
                    "--credentials-dir", str(creds)]  # fmt: skip
            for p in ports:
                args += ["--port", p]
            first = run(args)
            assert link.dropped.is_set()
            assert first.returncode == 1, first.stdout + first.stderr
            table = {line.split()[0]: line for line in first.stdout.splitlines() if line.strip()}
            assert "provisioned, verified" in table[boards[0][0]]
            assert "provisioned, verified" in table[boards[1][0]]
            assert "FAILED mid-write" in table[link.url]
            assert "re-run the same command" in first.stdout
            assert "2 of 3 boards done; 1 failed" in first.stderr
            assert ledger.verify(led).records == 2

            second = run(args)
            assert second.returncode == 0, second.stdout + second.stderr
            table = {line.split()[0]: line for line in second.stdout.splitlines() if line.strip()}
            assert "already done" in table[boards[0][0]]
            assert "provisioned, verified" in table[link.url]
        finally:
            link.close()
        verdict = ledger.verify(led)
        assert verdict.ok and verdict.records == 3
        text = led.read_text()
        keys = []
        for _, mac, flash in boards:
            got = load_credentials(creds / f"robot-{mac.replace(':', '')}.json")
            assert got.mac == mac
            keys += [e.key for e in got.identities]
            # the board holds the keys its file names: read its flash file directly
            image = flash.read_bytes()
            assert all(e.key in image for e in got.identities)
        assert len(set(keys)) == 6  # robot + alice on each board, all different
        assert not any(k.hex() in text for k in keys)
