"""The real, unmodified esptool (as a subprocess) against the emulated ROM loader.

Over ``socket://`` and over a pty, with esptool's flasher stub (its default) and with
``--no-stub``; the emulated flash is checked byte for byte afterwards.
"""

from __future__ import annotations

import json
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from rig.rom.chip import EfuseBlock
from rig.rom.protocol import Event, Reset, RomLoader, RunUserCode
from rig.rom.server import RomServer, Transport, esptool_stub_entries
from rig.sim.flash import MemoryFlash

pytestmark = pytest.mark.slow

MAC = "AA:BB:CC:DD:EE:FE"
MODES = ["stub", "no-stub"]


@dataclass
class Rom:
    url: str
    flash: MemoryFlash
    server: RomServer
    reboots: list[Event] = field(default_factory=list)


def _start(transport: Transport = "tcp", size: int = 4 << 20) -> Rom:
    flash = MemoryFlash(size)
    loader = RomLoader(
        flash, EfuseBlock(bytes.fromhex(MAC.replace(":", ""))), stub_entries=esptool_stub_entries()
    )
    rom = Rom("", flash, RomServer(loader, transport=transport))
    rom.server.on_reset = rom.reboots.append
    rom.url = rom.server.start()
    return rom


@pytest.fixture
def rom() -> Iterator[Rom]:
    r = _start()
    yield r
    r.server.stop()
    assert r.server.failure is None


@pytest.fixture
def rom_pty() -> Iterator[Rom]:
    r = _start("pty")
    yield r
    r.server.stop()
    assert r.server.failure is None


def esptool(
    url: str, *args: str, mode: str = "stub", after: str = "no-reset", check: bool = True
) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "esptool", "--chip", "esp32s3", "--port", url]
    cmd += ["--before", "no-reset", "--after", after]
    if mode == "no-stub":
        cmd.append("--no-stub")
    proc = subprocess.run(
        [*cmd, *args], capture_output=True, text=True, timeout=90, stdin=subprocess.DEVNULL
    )
    if check and proc.returncode != 0:
        pytest.fail(f"esptool {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout}\n"
                    f"{proc.stderr}")
    return proc


def nvs_like_image(size: int = 24 * 1024, seed: int = 7) -> bytes:
    """Mostly erased pages with some entropy, like an NVS partition (compresses well)."""
    rng = random.Random(seed)
    image = bytearray(b"\xff" * size)
    for page in range(0, size, 4096):
        n = rng.randrange(200, 1200)
        image[page : page + n] = rng.randbytes(n)
    return bytes(image)


@pytest.mark.parametrize("mode", MODES)
def test_read_mac(rom: Rom, mode: str) -> None:
    out = esptool(rom.url, "read-mac", mode=mode).stdout
    assert "MAC:                aa:bb:cc:dd:ee:fe" in out
    assert "ESP32-S3 (QFN56) (revision v0.2)" in out
    assert ("Stub flasher running" in out) == (mode == "stub")


@pytest.mark.parametrize("mode", MODES)
def test_flash_id_reports_the_emulated_chip(mode: str) -> None:
    r = _start(size=8 << 20)
    try:
        out = esptool(r.url, "flash-id", mode=mode).stdout
    finally:
        r.server.stop()
    assert "Manufacturer: ef" in out
    assert "Device: 4017" in out
    assert "Detected flash size: 8MB" in out


@pytest.mark.parametrize(
    ("mode", "compress"),
    [("stub", None), ("stub", "--no-compress"), ("no-stub", None), ("no-stub", "--compress")],
)
def test_write_flash_lands_in_the_emulated_flash(
    rom: Rom, tmp_path: Path, mode: str, compress: str | None
) -> None:
    rom.flash.write(0x8000, b"\x00" * 16)  # a neighbour that must survive
    rom.flash.write(0x9000, b"\x00" * 0x6000)  # stale content: must be erased first
    image = nvs_like_image()
    path = tmp_path / "nvs.bin"
    path.write_bytes(image)
    args = ["write-flash", *([compress] if compress else []), "0x9000", str(path)]
    out = esptool(rom.url, *args, mode=mode).stdout
    assert "Hash of data verified." in out
    expect_compressed = compress == "--compress" or (mode == "stub" and compress is None)
    assert ("compressed)" in out) == expect_compressed
    assert rom.flash.read(0x9000, len(image)) == image
    assert rom.flash.read(0x8000, 16) == b"\x00" * 16
    assert rom.flash.read(0xF000, 0x1000) == b"\xff" * 0x1000


@pytest.mark.parametrize("mode", MODES)
def test_read_flash_returns_the_emulated_flash(rom: Rom, tmp_path: Path, mode: str) -> None:
    data = random.Random(3).randbytes(0x3000)
    rom.flash.write(0x9000, data)
    out_file = tmp_path / "read.bin"
    esptool(rom.url, "read-flash", "0x9000", hex(len(data)), str(out_file), mode=mode)
    assert out_file.read_bytes() == data


@pytest.mark.parametrize("mode", MODES)
def test_verify_flash_passes_on_a_match_and_fails_on_a_difference(
    rom: Rom, tmp_path: Path, mode: str
) -> None:
    image = nvs_like_image(8192)
    rom.flash.write(0x9000, image)
    path = tmp_path / "image.bin"
    path.write_bytes(image)
    ok = esptool(rom.url, "verify-flash", "0x9000", str(path), mode=mode)
    assert "Verification successful" in ok.stdout or "verified" in ok.stdout.lower()
    rom.flash.write(0x9000 + 100, b"\x00")
    bad = esptool(rom.url, "verify-flash", "--diff", "0x9000", str(path), mode=mode, check=False)
    assert bad.returncode != 0
    assert "0x00009064" in bad.stdout + bad.stderr  # --diff names the differing address


@pytest.mark.parametrize("mode", MODES)
def test_erase_region_erases_exactly_the_region(rom: Rom, mode: str) -> None:
    rom.flash.write(0x8000, b"\x00" * 0x8000)
    esptool(rom.url, "erase-region", "0x9000", "0x6000", mode=mode)
    assert rom.flash.read(0x9000, 0x6000) == b"\xff" * 0x6000
    assert rom.flash.read(0x8000, 0x1000) == b"\x00" * 0x1000
    assert rom.flash.read(0xF000, 0x1000) == b"\x00" * 0x1000


def test_over_a_pty_with_and_without_the_stub(rom_pty: Rom, tmp_path: Path) -> None:
    assert rom_pty.url.startswith("/dev/")
    image = nvs_like_image(16 * 1024, seed=11)
    path = tmp_path / "img.bin"
    path.write_bytes(image)
    esptool(rom_pty.url, "write-flash", "0x9000", str(path))
    assert rom_pty.flash.read(0x9000, len(image)) == image
    back = tmp_path / "back.bin"
    esptool(rom_pty.url, "read-flash", "0x9000", hex(len(image)), str(back))
    assert back.read_bytes() == image
    out = esptool(rom_pty.url, "read-mac", mode="no-stub").stdout
    assert "aa:bb:cc:dd:ee:fe" in out
    esptool(rom_pty.url, "erase-region", "0x9000", "0x1000", mode="no-stub")
    assert rom_pty.flash.read(0x9000, 0x1000) == b"\xff" * 0x1000


def test_after_reset_sequences_reboot_the_board(rom: Rom) -> None:
    esptool(rom.url, "read-mac", after="no-reset")
    assert rom.reboots == []
    esptool(rom.url, "read-mac", after="hard-reset")
    assert rom.reboots == [Reset("hard-reset")]
    esptool(rom.url, "read-mac", mode="no-stub", after="soft-reset")
    assert rom.reboots[-1] == RunUserCode()
    esptool(rom.url, "read-mac", after="watchdog-reset")
    assert rom.reboots[-1] == Reset("watchdog-reset")
    # and the loader is still there for the next client
    assert "aa:bb:cc:dd:ee:fe" in esptool(rom.url, "read-mac").stdout


def test_bare_write_flash_of_24k_at_0x9000_wall_time(rom: Rom, tmp_path: Path) -> None:
    """The figure the provisioning benchmark compares against (printed; run with -s)."""
    image = nvs_like_image()
    path = tmp_path / "nvs.bin"
    path.write_bytes(image)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        esptool(rom.url, "write-flash", "0x9000", str(path))
        times.append(time.perf_counter() - t0)
    assert rom.flash.read(0x9000, len(image)) == image
    best = min(times)
    print(f"\nbare esptool write-flash 24 KiB @0x9000 (stub, -z): best {best:.3f} s "
          f"of {', '.join(f'{t:.3f}' for t in times)}")
    assert best < 10


def _rig_command() -> list[str]:
    script = Path(sys.executable).parent / "rig"
    return [str(script)] if script.exists() else [sys.executable, "-c",
                                                  "from rig.cli import main; main()"]


def _start_cli(flash: Path, *extra: str) -> tuple[subprocess.Popen[str], dict[str, str]]:
    proc = subprocess.Popen(
        [*_rig_command(), "rom-server", "--flash", str(flash), "--mac", MAC.lower(), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line, f"rom-server printed nothing; stderr: {proc.stderr.read() if proc.stderr else ''}"
    return proc, json.loads(line)


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT])
def test_rom_server_command_contract(tmp_path: Path, stop_signal: signal.Signals) -> None:
    flash = tmp_path / "flash.bin"
    proc, info = _start_cli(flash)
    try:
        assert info == {"rom": info["rom"], "mac": MAC}
        assert info["rom"].startswith("socket://127.0.0.1:")
        assert flash.stat().st_size == 4 << 20
        table = flash.read_bytes()[0x8000:0x8020]
        assert table[:2] == b"\xaa\x50" and table[12:15] == b"nvs"
        image = nvs_like_image(seed=5)
        (tmp_path / "nvs.bin").write_bytes(image)
        esptool(info["rom"], "write-flash", "0x9000", str(tmp_path / "nvs.bin"))
    finally:
        proc.send_signal(stop_signal)
        rc = proc.wait(timeout=15)
    assert rc == 0, proc.stderr.read() if proc.stderr else ""
    content = flash.read_bytes()
    assert content[0x9000 : 0x9000 + len(image)] == image
    assert content[0x8000:0x8020] == table
    # The file is the board's flash: a second server serves the same content.
    proc2, info2 = _start_cli(flash, "--pty")
    try:
        assert info2["rom"].startswith("/dev/")
        back = tmp_path / "back.bin"
        esptool(info2["rom"], "read-flash", "0x9000", hex(len(image)), str(back))
        assert back.read_bytes() == image
    finally:
        proc2.send_signal(signal.SIGTERM)
        assert proc2.wait(timeout=15) == 0


def test_rom_server_bad_arguments_are_one_line_errors(tmp_path: Path) -> None:
    for args, needle in (
        (["--flash", str(tmp_path / "f.bin"), "--mac", "AA:BB:CC:DD:EE"], "MAC"),
        (["--flash", str(tmp_path / "f.bin"), "--mac", "01:00:00:00:00:00"], "multicast"),
    ):
        proc = subprocess.run(
            [*_rig_command(), "rom-server", *args], capture_output=True, text=True, timeout=30
        )
        assert proc.returncode == 2
        assert needle in proc.stderr and "Traceback" not in proc.stderr
        assert proc.stdout == ""
    odd = tmp_path / "odd.bin"
    odd.write_bytes(b"\xff" * 4096 * 3)
    proc = subprocess.run(
        [*_rig_command(), "rom-server", "--flash", str(odd), "--mac", MAC],
        capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "power of two" in lines[0]
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        busy = subprocess.run(
            [*_rig_command(), "rom-server", "--flash", str(tmp_path / "g.bin"), "--mac", MAC,
             "--port", str(port)],
            capture_output=True, text=True, timeout=30,
        )
    assert busy.returncode == 1 and "pick another --port" in busy.stderr, busy.stderr
    assert len(busy.stderr.strip().splitlines()) == 1


def test_stub_left_running_is_found_again_and_erase_flash_works(rom: Rom) -> None:
    rom.flash.write(0x200000, b"\x00" * 64)
    esptool(rom.url, "read-mac", after="no-reset-stub")
    assert rom.server.loader.stub_running
    out = esptool(rom.url, "erase-flash").stdout
    assert "Stub flasher is already running" in out
    assert rom.flash.read(0x200000, 64) == b"\xff" * 64
    assert not rom.server.loader.stub_running  # --after no-reset took it back to the ROM
    refused = esptool(rom.url, "erase-flash", mode="no-stub", check=False)
    assert refused.returncode != 0 and "does not support" in refused.stdout + refused.stderr


def test_flash_status_and_sfdp_commands(rom: Rom) -> None:
    assert "Flash memory status: 0x0200" in esptool(rom.url, "read-flash-status").stdout
    out = esptool(rom.url, "read-flash-sfdp", "0", "4", mode="no-stub").stdout
    assert "SFDP[0..3]: 0x53 0x46 0x44 0x50" in out


def test_a_loader_exception_drops_the_session_not_the_server(rom: Rom) -> None:
    real = rom.server.loader.receive_data
    calls = {"n": 0}

    def flaky(data: bytes) -> list[Event]:
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("injected loader bug")
        return real(data)

    rom.server.loader.receive_data = flaky  # type: ignore[method-assign]
    host, port = rom.url.removeprefix("socket://").split(":")
    with socket.create_connection((host, int(port)), timeout=5) as s:
        s.sendall(b"\xc0\x00\x08\x00\x00\x00\x00\x00\x00\xc0")
        assert s.recv(100) == b""  # the server hung up on this session
    assert rom.server.client_errors == ["RuntimeError: injected loader bug"]
    assert "aa:bb:cc:dd:ee:fe" in esptool(rom.url, "read-mac", mode="no-stub").stdout
