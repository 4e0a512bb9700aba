"""`rig emulate --host`: every socket binds the one address given (loopback by default),
including the telemetry sender, which used to send from 0.0.0.0."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from rig.commands.emulate import build_options
from rig.errors import UsageError
from rig.target import SpawnedEmulator

NO_PORTS: dict[str, int | None] = {
    "dtls": None, "command": None, "telemetry": None, "rom": None, "control": None,
}


def _telemetry_source(host: str, port: int) -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as listener:
        listener.bind((host, port))
        listener.settimeout(30)
        _, (source, _) = listener.recvfrom(2048)
    return str(source)


def _emulator_sockets(pid: int) -> set[str]:
    """Local addresses of the process's IPv4 sockets, from /proc (no root tools needed)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        target = str(fd.readlink()) if fd.is_symlink() else ""
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    local = set()
    for table in ("tcp", "udp"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] in inodes:
                hex_ip = fields[1].split(":")[0]
                local.add(socket.inet_ntoa(bytes.fromhex(hex_ip)[::-1]))
    return local


@pytest.mark.slow
@pytest.mark.parametrize("host", [None, "127.0.0.2"])
def test_every_socket_binds_the_host_and_telemetry_comes_from_it(
    tmp_path: Path, host: str | None
) -> None:
    extra = [] if host is None else ["--host", host]
    expect = host or "127.0.0.1"
    emu = SpawnedEmulator.start(tmp_path / "state", clock="real", extra_args=extra)
    try:
        ready = emu.info
        assert ready.host == expect
        assert str(ready.rom).startswith(f"socket://{expect}:")
        assert str(ready.extra["portal"]).startswith(f"http://{expect}:")
        assert _telemetry_source(expect, ready.telemetry_port) == expect
        # no socket of the emulator listens or sends on any other address (0.0.0.0 included)
        assert _emulator_sockets(emu.process.pid) == {expect}
    finally:
        emu.close()


def test_host_must_be_an_ipv4_address(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="not an IPv4 address"):
        build_options(tmp_path, None, "real", None, NO_PORTS, None, None, True, 0, "robot")
    opts = build_options(tmp_path, None, "real", None, NO_PORTS, None, None, True, 0, "127.0.0.3")
    assert opts.host == "127.0.0.3"


def test_rig_emulate_refuses_a_bad_host_in_one_line(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "rig", "emulate", "--state-dir", str(tmp_path / "s"),
         "--host", "not-an-ip"],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "not an IPv4 address" in proc.stderr
