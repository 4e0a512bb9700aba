"""``rig lab demo``: a whole labgrid lab on one machine, for CI and demos.

A labgrid coordinator; per board an emulator posing as a board (``rig emulate --as-board``,
its bench host inside), provisioned with provision-keys; one ``labgrid-exporter`` per board
exporting the board's UART and its ROM loader (ptys, the loader's in front of its socket,
both served by the exporter's own ser2net as RFC 2217) and its network side; a place per
board matching that exporter's group. Every process runs in its own process group, so
stopping the lab leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO

from rig.errors import UserError
from rig.lab.client import LabClient, LabError, labgrid_tool
from rig.lab.config import exporter_config
from rig.lab.romline import RomLine
from rig.target import ReadyInfo

START_TIMEOUT_S = 90.0
STOP_TIMEOUT_S = 10.0
OPERATORS = ("alice", "bob")


def ser2net_binary() -> str | None:
    """Where labgrid's exporter will find ser2net (PATH, else Debian's /usr/sbin)."""
    found = shutil.which("ser2net")
    if found is None and os.path.isfile("/usr/sbin/ser2net"):
        found = "/usr/sbin/ser2net"
    return found


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def wait_until(what: str, ready: Callable[[], bool], timeout_s: float,
               alive: Callable[[], str | None] = lambda: None) -> None:
    deadline = time.monotonic() + timeout_s
    while not ready():
        dead = alive()
        if dead:
            raise LabError(f"{what}: {dead}")
        if time.monotonic() > deadline:
            raise LabError(f"{what} within {timeout_s:g} s")
        time.sleep(0.2)


def accepts(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=1.0):
            return True
    except OSError:
        return False


@dataclass
class Child:
    """A process of the lab, in its own process group, its output in a log file."""

    name: str
    proc: subprocess.Popen[str]
    log: IO[str]

    def dead(self) -> str | None:
        code = self.proc.poll()
        if code is None:
            return None
        return f"{self.name} exited with status {code} (see {self.log.name})"

    def stop(self) -> None:
        # the whole group: the exporter's ser2net children go with it
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        # the leader is gone: anything it left in its group (ser2net) goes too
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self.log.close()


def spawn(name: str, args: list[str], cwd: Path, log_path: Path,
          stdout_pipe: bool = False) -> Child:
    log = log_path.open("a")
    os.chmod(log_path, 0o600)
    proc = subprocess.Popen(args, cwd=cwd, stdout=subprocess.PIPE if stdout_pipe else log,
                            stderr=log, stdin=subprocess.DEVNULL, text=True,
                            start_new_session=True)
    return Child(name, proc, log)


@dataclass
class Board:
    place: str
    info: ReadyInfo
    credentials: Path


@dataclass
class DemoLab:
    """The lab: start() brings it up, stop() takes every process down."""

    state_dir: Path
    boards: int
    children: list[Child] = field(default_factory=list)
    coordinator: str = ""
    placed: list[Board] = field(default_factory=list)
    rom_lines: list[RomLine] = field(default_factory=list)

    def start(self) -> DemoLab:
        if self.boards < 1:
            raise UserError("--boards must be at least 1")
        if ser2net_binary() is None:
            raise UserError("ser2net is not installed (labgrid's exporter serves the boards' "
                            "serial ports through it): apt-get install ser2net")
        self.state_dir.mkdir(parents=True, exist_ok=True)
        os.chmod(self.state_dir, 0o700)
        try:
            self._start_coordinator()
            client = LabClient(self.coordinator)
            # the boards boot and are provisioned side by side (provisioning is the slow part)
            with ThreadPoolExecutor(max_workers=self.boards) as pool:
                self.placed.extend(pool.map(self._start_board, range(1, self.boards + 1)))
            wait_until("the exporters did not register their resources",
                       lambda: self._all_exported(client), START_TIMEOUT_S, self._any_dead)
            known = set(client.places())
            for board in self.placed:
                if board.place not in known:
                    client.check("create", place=board.place)
                    client.check("add-match", f"{self._exporter(board.place)}/{board.place}/*",
                                 place=board.place)
        except BaseException:
            self.stop()
            raise
        return self

    @staticmethod
    def _exporter(place: str) -> str:
        return f"bench-{place}"

    def _any_dead(self) -> str | None:
        for child in self.children:
            dead = child.dead()
            if dead:
                return dead
        return None

    def _all_exported(self, client: LabClient) -> bool:
        listed = set(client.resources())
        return all(f"{self._exporter(b.place)}/{b.place}/RigBoardNetwork" in listed
                   for b in self.placed)

    def _start_coordinator(self) -> None:
        folder = self.state_dir / "coordinator"
        folder.mkdir(exist_ok=True)
        port = free_port()
        self.coordinator = f"127.0.0.1:{port}"
        child = spawn("labgrid-coordinator",
                      [labgrid_tool("labgrid-coordinator"), "-l", self.coordinator],
                      folder, folder / "coordinator.log")
        self.children.append(child)
        wait_until("the labgrid coordinator did not listen", lambda: accepts("127.0.0.1", port),
                   START_TIMEOUT_S, child.dead)

    def _start_board(self, n: int) -> Board:
        place = f"board-{n}"
        folder = self.state_dir / place
        folder.mkdir(exist_ok=True)
        os.chmod(folder, 0o700)
        emu = spawn(f"emulator {place}", [sys.executable, "-m", "rig", "emulate", "--as-board",
                                          "--clock", "real", "--state-dir", str(folder / "board"),
                                          "--port-base", "0"],
                    folder, folder / "emulator.log", stdout_pipe=True)
        self.children.append(emu)
        info = ReadyInfo.parse(read_ready_line(emu, START_TIMEOUT_S))
        bench = str(info.extra.get("bench_host") or "")
        info = ReadyInfo(info.mac, info.uart, info.rom, info.dtls_port, info.command_port,
                         info.telemetry_port, None, info.host, {**info.extra, "bench": bench})
        credentials = folder / "credentials.json"
        provision(info, credentials)
        # the ROM loader socket as a serial device, which the exporter serves through ser2net
        # as RFC 2217 like the UART (rig/lab/romline.py says what a pty cannot carry)
        rom_host, _, rom_port = (info.rom or "").removeprefix("socket://").rpartition(":")
        line = RomLine(rom_host, int(rom_port)).start()
        self.rom_lines.append(line)
        exported = ReadyInfo(info.mac, info.uart, line.path, info.dtls_port, info.command_port,
                             info.telemetry_port, None, info.host, info.extra)
        config = folder / "exporter.yaml"
        config.write_text(exporter_config({place: exported}))
        os.chmod(config, 0o600)
        env_child = spawn(f"labgrid-exporter {place}",
                          [labgrid_tool("labgrid-exporter"), "-c", self.coordinator,
                           "-n", self._exporter(place), "--hostname", "127.0.0.1", str(config)],
                          folder, folder / "exporter.log")
        self.children.append(env_child)
        return Board(place, info, credentials)

    def ready_line(self) -> str:
        return json.dumps({
            "coordinator": self.coordinator,
            "places": [b.place for b in self.placed],
            "credentials": {b.place: str(b.credentials) for b in self.placed},
            "state_dir": str(self.state_dir),
        })

    def stop(self) -> None:
        # exporters first (they release their ser2net), then the boards, the coordinator last
        for child in reversed(self.children):
            child.stop()
        self.children.clear()
        for line in self.rom_lines:
            line.stop()
        self.rom_lines.clear()


def read_ready_line(child: Child, timeout_s: float) -> str:
    """The child's JSON ready line on stdout (read on a thread, so a silent child times out)."""
    assert child.proc.stdout is not None
    stdout = child.proc.stdout
    got: list[str] = []

    def reader() -> None:
        for line in stdout:
            if line.strip().startswith("{"):
                got.append(line)
                return

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    thread.join(timeout_s)
    if not got:
        raise LabError(f"{child.name} printed no ready line within {timeout_s:g} s "
                       f"({child.dead() or 'still running'}; see {child.log.name})")
    return got[0]


def provision(info: ReadyInfo, credentials: Path) -> None:
    """provision-keys over the board's ROM port, as a lab technician would before a run."""
    if info.rom is None:
        raise LabError("the board has no ROM port to provision it through")
    tool = Path(sys.executable).parent / "provision-keys"
    cmd = [str(tool) if tool.exists() else "provision-keys", "--port", info.rom,
           "--credentials-out", str(credentials), "--force", "--host", info.host,
           "--dtls-port", str(info.dtls_port), "-q"]
    for name in OPERATORS:
        cmd += ["--operator", name]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180,
                          stdin=subprocess.DEVNULL, check=False)
    if proc.returncode != 0:
        raise LabError(f"provision-keys failed on {info.mac}: {proc.stderr.strip()[-300:]}")


def run_demo(state_dir: Path, boards: int, out: IO[str] | None = None) -> int:
    """Start the lab, print its ready line, run until SIGINT/SIGTERM, stop it; returns 0."""
    stop = threading.Event()

    def request_stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, request_stop)
                for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    lab = DemoLab(state_dir, boards)
    try:
        lab.start()
        stream = out if out is not None else sys.stdout
        stream.write(lab.ready_line() + "\n")
        stream.flush()
        while not stop.wait(0.5):
            dead = lab._any_dead()
            if dead:
                raise LabError(f"the demo lab lost a process: {dead}")
    finally:
        lab.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
