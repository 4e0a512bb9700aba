"""Targets: the thing under test, whether an emulator the rig spawns, one already running, or a
real board on a serial port and a network address.

In labgrid's terms a :class:`ReadyInfo` is the resource (what exists and where), a target
hands out drivers (bench client, links) for it. Suites and the console use only this API.
"""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from rig.emulator.bench_api import BenchClient
from rig.emulator.faults import BenchActions, FaultInjector
from rig.errors import UserError
from rig.links.dtls_client import Credentials, DtlsControlClient, load_credentials
from rig.links.telemetry import TelemetryListener

READY_KEYS = ("mac", "uart", "rom", "dtls_port", "command_port", "telemetry_port", "control")


class TargetError(UserError):
    """A target could not be started, attached or reached."""


@dataclass(frozen=True)
class ReadyInfo:
    """The emulator's ready line (**contract**, DESIGN.md), or a real board's equivalent."""

    mac: str
    uart: str
    rom: str | None
    dtls_port: int
    command_port: int
    telemetry_port: int
    control: str | None
    host: str = "127.0.0.1"
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def parse(cls, line: str) -> ReadyInfo:
        try:
            data = json.loads(line)
        except json.JSONDecodeError as exc:
            raise TargetError(f"emulator ready line is not JSON ({exc}): {line[:200]!r}") from None
        if not isinstance(data, dict):
            raise TargetError(f"emulator ready line is not a JSON object: {line[:200]!r}")
        missing = [k for k in READY_KEYS if k not in data]
        if missing:
            raise TargetError(f"emulator ready line lacks {', '.join(missing)}: {line[:200]!r}")
        extra = {k: v for k, v in data.items() if k not in READY_KEYS and k != "host"}
        return cls(
            mac=str(data["mac"]),
            uart=str(data["uart"]),
            rom=None if data["rom"] is None else str(data["rom"]),
            dtls_port=int(data["dtls_port"]),
            command_port=int(data["command_port"]),
            telemetry_port=int(data["telemetry_port"]),
            control=None if data["control"] is None else str(data["control"]),
            host=str(data.get("host", "127.0.0.1")),
            extra=extra,
        )

    def to_json(self) -> str:
        body: dict[str, Any] = {k: getattr(self, k) for k in READY_KEYS}
        body["host"] = self.host
        body.update(self.extra)
        return json.dumps(body)


class Target:
    """Common face of every target kind."""

    kind = "target"

    def __init__(self, info: ReadyInfo) -> None:
        self.info = info
        self._bench: BenchClient | None = None

    @property
    def is_emulator(self) -> bool:
        return self.info.control is not None

    def bench(self) -> BenchClient:
        """The bench control API (emulators only; a real bench uses the fault board)."""
        if self.info.control is None:
            raise TargetError(f"{self.kind} target has no bench control API")
        if self._bench is None:
            self._bench = BenchClient(self.info.control)
        return self._bench

    @property
    def stepped(self) -> bool:
        """True when time on this target moves only through :meth:`wait` (a stepped emulator)."""
        return self.is_emulator and self.info.extra.get("clock") == "stepped"

    @property
    def actions(self) -> BenchActions:
        """E-stop, power cycle, service action, ground truth (emulators only)."""
        return BenchActions(self.bench())

    @property
    def faults(self) -> FaultInjector:
        """Fault injection through the bench API (emulators only)."""
        return FaultInjector(self.bench())

    def ground_truth(self) -> dict[str, Any]:
        """The emulator's ground truth (docs/bench-api.md, ``status``)."""
        return self.actions.ground_truth()

    def wait(self, ms: float) -> None:
        """Let ``ms`` of board time pass: advance a stepped clock, or sleep on real time."""
        if ms < 0:
            raise ValueError(f"cannot wait a negative time ({ms} ms)")
        if self.stepped:
            self.actions.advance_ms(ms)
        else:
            time.sleep(ms / 1000)

    def dtls_client(
        self,
        credentials: Credentials | str | Path,
        identity: str | None = None,
        role: str | None = None,
        timeout_s: float = 5.0,
    ) -> DtlsControlClient:
        """A (not yet connected) DTLS control client to this target for a credentials file."""
        creds = (
            credentials if isinstance(credentials, Credentials) else load_credentials(credentials)
        )
        return DtlsControlClient.from_credentials(
            creds, identity=identity, role=role, host=self.info.host,
            port=self.info.dtls_port, timeout_s=timeout_s,
        )

    def telemetry_listener(self) -> TelemetryListener:
        """Bound to the UDP port this target sends telemetry to."""
        return TelemetryListener("127.0.0.1" if self.is_emulator else "0.0.0.0",
                                 self.info.telemetry_port)

    def close(self) -> None:
        if self._bench is not None:
            self._bench.close()
            self._bench = None

    def __enter__(self) -> Target:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AttachedEmulator(Target):
    """An emulator someone else started; we only know its ready line."""

    kind = "emu-attach"

    @classmethod
    def from_file(cls, path: str | Path) -> AttachedEmulator:
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise TargetError(f"cannot read the ready line from {path}: {exc.strerror}") from None
        lines = [line for line in text.splitlines() if line.strip().startswith("{")]
        if not lines:
            raise TargetError(f"{path} holds no emulator ready line (a JSON object)")
        return cls(ReadyInfo.parse(lines[-1]))


class SpawnedEmulator(Target):
    """An emulator process this rig starts and stops (``rig emulate``)."""

    kind = "emu"

    def __init__(self, info: ReadyInfo, process: subprocess.Popen[str], state_dir: Path,
                 temp: tempfile.TemporaryDirectory[str] | None) -> None:
        super().__init__(info)
        self.process = process
        self.state_dir = state_dir
        self._temp = temp

    @classmethod
    def start(
        cls,
        state_dir: str | Path | None = None,
        clock: str = "stepped",
        mac: str | None = None,
        extra_args: list[str] | None = None,
        timeout_s: float = 30.0,
        stderr: IO[str] | int | None = None,
    ) -> SpawnedEmulator:
        temp = None
        if state_dir is None:
            temp = tempfile.TemporaryDirectory(prefix="rig-emu-")
            state_dir = temp.name
        args = [sys.executable, "-m", "rig", "emulate", "--state-dir", str(state_dir),
                "--port-base", "0", "--clock", clock]
        if mac is not None:
            args += ["--mac", mac]
        args += extra_args or []
        proc = subprocess.Popen(
            args, stdout=subprocess.PIPE, stderr=stderr, stdin=subprocess.DEVNULL, text=True,
        )
        assert proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        line = ""
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if line.strip().startswith("{") or not line:
                break
        if not line.strip().startswith("{"):
            proc.kill()
            proc.wait()
            raise TargetError(
                f"emulator did not print its ready line within {timeout_s:.0f} s "
                f"(exit status {proc.returncode}); run `rig emulate` by hand to see why"
            )
        return cls(ReadyInfo.parse(line), proc, Path(state_dir), temp)

    def close(self) -> None:
        super().close()
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        if self.process.stdout is not None:
            self.process.stdout.close()
        if self._temp is not None:
            with contextlib.suppress(OSError):
                self._temp.cleanup()


def parse_board_spec(spec: str) -> ReadyInfo:
    """``uart=/dev/ttyUSB0,host=IP[,rom=PORT][,dtls_port=N]...`` -> a real board's ReadyInfo."""
    fields: dict[str, str] = {}
    for part in spec.split(","):
        key, sep, value = part.partition("=")
        if not sep or not key or not value:
            raise TargetError(f"board target part {part!r} is not KEY=VALUE")
        fields[key.strip()] = value.strip()
    for required in ("uart", "host"):
        if required not in fields:
            raise TargetError(f"board target needs {required}=...: got {spec!r}")
    known = {"uart", "host", "rom", "faults", "mac", "dtls_port", "command_port", "telemetry_port"}
    unknown = set(fields) - known
    if unknown:
        raise TargetError(
            f"board target has unknown keys {sorted(unknown)}; known: {sorted(known)}"
        )
    try:
        return ReadyInfo(
            mac=fields.get("mac", ""),
            uart=fields["uart"],
            rom=fields.get("rom"),
            dtls_port=int(fields.get("dtls_port", "5684")),
            command_port=int(fields.get("command_port", "8888")),
            telemetry_port=int(fields.get("telemetry_port", "9999")),
            control=None,
            host=fields["host"],
            extra={"faults": fields["faults"]} if "faults" in fields else {},
        )
    except ValueError as exc:
        raise TargetError(f"board target port is not a number: {exc}") from None


class BoardTarget(Target):
    kind = "board"

