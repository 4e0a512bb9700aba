"""A provisioned `rig emulate` subprocess for the hostile-input tests, and probes that prove
every port still serves (bench API op, DTLS handshake + command, esptool read-mac, portal)."""

from __future__ import annotations

import json
import resource
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from firmware_ref.partitions import DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE
from firmware_ref.settings import PskIdentity
from provisioning.image import ProvisioningPlan, build_image
from rig.emulator.bench_api import BenchClient
from rig.links import control_codec as cp
from rig.links.dtls_client import Credential, DtlsControlClient
from rig.rom.flashfile import open_flash_file

MAC = "7C:DF:A1:00:00:77"
ROBOT_ID = "robot-7CDFA1000077"
ROBOT_KEY = bytes(range(40, 72))
BIN = Path(sys.executable).parent


def provisioned_state(root: Path) -> Path:
    """A state dir whose flash already holds provisioning's NVS image (robot key only)."""
    state = root / "state"
    state.mkdir(parents=True)
    flash = open_flash_file(state / "flash.bin")
    image = build_image(ProvisioningPlan(PskIdentity(ROBOT_ID, ROBOT_KEY)).layout(),
                        DEFAULT_NVS_SIZE)
    flash.write(DEFAULT_NVS_OFFSET, image)
    flash.close()
    return state


def until(cond: Callable[[], Any], timeout_s: float = 60.0, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        assert time.monotonic() < deadline, f"{what} not reached in {timeout_s:.0f} s"
        time.sleep(0.05)


@dataclass
class Emulator:
    process: subprocess.Popen[str]
    ready: dict[str, Any]
    stderr_path: Path

    def alive(self) -> bool:
        return self.process.poll() is None

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def rss_kb(self) -> int:
        for line in Path(f"/proc/{self.process.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise AssertionError("no VmRSS")

    def open_fds(self) -> int:
        return len(list(Path(f"/proc/{self.process.pid}/fd").iterdir()))

    def addr(self, key: str) -> tuple[str, int]:
        value = str(self.ready[key])
        value = value.removeprefix("socket://").removeprefix("http://").rstrip("/")
        host, _, port = value.rpartition(":")
        return host, int(port)

    def bench(self, timeout_s: float = 30.0) -> BenchClient:
        return BenchClient(str(self.ready["control"]), timeout_s=timeout_s)

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def spawn(root: Path, *extra: str, nofile: int | None = None) -> Emulator:
    """`rig emulate` on a provisioned state dir, stepped clock; ``nofile`` lowers its
    RLIMIT_NOFILE (only in the child) to run it out of descriptors safely."""
    state = provisioned_state(root)
    stderr_path = root / "emulator.stderr"
    err: IO[str] = stderr_path.open("w")

    def limit() -> None:
        if nofile is not None:
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

    proc = subprocess.Popen(
        [sys.executable, "-m", "rig", "emulate", "--state-dir", str(state), "--mac", MAC,
         "--port-base", "0", "--clock", "stepped", "--no-pace", *extra],
        stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL, text=True,
        preexec_fn=limit,
    )
    err.close()
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line.startswith("{"), f"no ready line: {stderr_path.read_text()}"
    emu = Emulator(proc, json.loads(line), stderr_path)
    with emu.bench() as bench:
        bench.call("advance", ms=400)  # boot self-test done: NORMAL
    return emu


# -- the probes: each port still serves ------------------------------------------------------

def probe_bench(emu: Emulator) -> dict[str, Any]:
    with emu.bench() as bench:
        hello: dict[str, Any] = bench.call("hello")
        assert hello["provisioned"] is True
        return hello


def probe_dtls(emu: Emulator) -> None:
    """A full handshake with the robot key and one command the firmware accepts."""
    client = DtlsControlClient(
        "127.0.0.1", int(emu.ready["dtls_port"]), Credential(ROBOT_ID, ROBOT_KEY, "robot"),
        timeout_s=10.0,
    )
    try:
        client.connect()
        reply = client.velocity(0.1)
        assert reply.result in (cp.ResultCode.ACCEPTED, cp.ResultCode.CLAMPED), reply
        assert client.velocity(0.0).result is cp.ResultCode.ACCEPTED
        assert client.release().result is cp.ResultCode.ACCEPTED
    finally:
        client.close()


def probe_esptool(emu: Emulator) -> None:
    """The real esptool reads the MAC over the ROM port (then leaves the board running)."""
    result = subprocess.run(
        [str(BIN / "esptool"), "--chip", "esp32s3", "--port", str(emu.ready["rom"]),
         "--after", "hard-reset", "read-mac"],
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert MAC.lower() in result.stdout.lower()


def probe_portal(emu: Emulator) -> None:
    host, port = emu.addr("portal")
    with socket.create_connection((host, port), timeout=30) as sock:
        sock.sendall(b"GET / HTTP/1.1\r\nHost: portal\r\n\r\n")
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
    assert data.startswith(b"HTTP/1.1 200"), data[:200]


def settle(emu: Emulator) -> None:
    """Out of download mode and past the boot self-test (NORMAL, DTLS up)."""
    with emu.bench() as bench:
        until(lambda: not bench.call("status")["download_mode"], what="board out of ROM")
        bench.call("advance", ms=400)
        assert bench.call("status")["safety"]["state"] == "SAFETY_NORMAL"


def probe_all(emu: Emulator) -> None:
    settle(emu)
    probe_bench(emu)
    probe_portal(emu)
    probe_dtls(emu)
    probe_esptool(emu)
    # esptool's hard reset reboots the board; it comes back with DTLS
    settle(emu)
    probe_dtls(emu)
    assert emu.alive(), emu.stderr()
