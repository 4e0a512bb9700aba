"""Console test helpers: real-clock in-process emulators (provisioned once, copied per test),
a bounded async wait for pilot tests, and a fixed backend for deterministic snapshots."""

from __future__ import annotations

import asyncio
import html
import math
import re
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from firmware_ref.net import control_proto as cp
from provisioning.flasher import EsptoolBoard
from provisioning.flow import ProvisionRequest, provision_board
from rig.console.backend import LiveBackend
from rig.console.model import EventLog, LogEntry, ProvisionProgress, Twist, View, ViewBuilder
from rig.emulator.bench_api import BenchClient
from rig.emulator.board import EmulatorOptions, PortPlan
from rig.emulator.faults import BenchActions
from rig.emulator.process import InProcessEmulator
from rig.links.dtls_client import load_credentials
from rig.target import AttachedEmulator, SpawnedEmulator

MAC = "7C:DF:A1:00:12:34"


def emulator(state_dir: Path) -> InProcessEmulator:
    return InProcessEmulator(
        EmulatorOptions(state_dir=state_dir, mac=MAC, clock="real", ports=PortPlan.from_base(0),
                        pace=False)
    )


def provision_template(root: Path) -> tuple[Path, Path]:
    """A provisioned board state directory and its credentials file (one operator, alice)."""
    state, creds = root / "board", root / "creds.json"
    with emulator(state) as emu:
        rom = emu.ready["rom"]
        with EsptoolBoard(rom) as board:
            provision_board(board, ProvisionRequest(operator_names=("alice",),
                                                    credentials_out=creds, force=True))
        bench = BenchActions(BenchClient(emu.ready["control"]))
        deadline = time.monotonic() + 30
        while not bench.hello()["provisioned"] and time.monotonic() < deadline:
            time.sleep(0.05)
        bench.client.close()
    return state, creds


@contextmanager
def live_console_backend(
    state_template: Path | None, tmp: Path, creds: Path | None
) -> Iterator[tuple[LiveBackend, BenchActions, SpawnedEmulator]]:
    """A real-time emulator in its own process (an in-process one would keep this process
    busy, and the pilot waits for CPU idle after every key), attached by its ready line."""
    state = tmp / "board"
    if state_template is not None:
        shutil.copytree(state_template, state)
    emu = SpawnedEmulator.start(state, clock="real", mac=MAC, stderr=subprocess.DEVNULL)
    try:
        info = emu.info
        credentials = load_credentials(creds) if creds is not None else None
        backend = LiveBackend(lambda: AttachedEmulator(info), "emu-test", credentials, creds)
        bench = BenchActions(BenchClient(info.control or ""))
        try:
            yield backend, bench, emu
        finally:
            bench.client.close()
    finally:
        emu.close()


# The least real time a condition gets: the console, its emulator and the pytest workers share
# a small CI runner with everything else, so a deadline only bounds how long a broken run
# waits; a healthy one meets each condition in well under a second.
MIN_DEADLINE_S = 30.0


async def until(cond: Callable[[], bool], timeout_s: float = 5.0, what: str = "") -> None:
    """Let the app run until ``cond()`` holds; fails after ``timeout_s`` of real time (at
    least ``MIN_DEADLINE_S``)."""
    timeout_s = max(timeout_s, MIN_DEADLINE_S)
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what or cond}")
        await asyncio.sleep(0.02)


def screen_text(svg: str) -> str:
    """The characters of an exported SVG screenshot, in order (for substring checks)."""
    text = re.sub(r"<[^>]+>", "", re.sub(r">\s+<", "><", svg))
    return html.unescape(text).replace("\xa0", " ")


def state_of(bench: BenchActions) -> str:
    safety = bench.ground_truth()["safety"]
    return "none" if safety is None else str(safety["state"])


# -- a fixed data source for snapshots ---------------------------------------------------------


def _telemetry() -> cp.Telemetry:
    return cp.Telemetry(
        seq=120, uptime_us=6_000_000, state=cp.WireSafetyState.SAFETY_RECOVERY_PENDING,
        reason="safety_reset requested", flags=cp.TelemetryFlag.ESTOP_ACTIVE
        | cp.TelemetryFlag.AUTHORITY_HELD, sessions=1, speed_limit_mps=0.8,
        motor_duty=(0.0, 0.0, 0.0, 0.0), wheel_radps=(0.0, 0.0, 0.0, 0.0), range_m=1.25,
        temperature_c=41.5, bus_voltage_v=7.38, current_a=0.42, heading_deg=87.5,
        last_cmd_age_ms=120, control_ticks=600, cmds_accepted=40, cmds_clamped=2,
        cmds_refused=1, datagrams_dropped=3, authority_holder="alice",
    )


def fixed_view(state: str = "SAFETY_RECOVERY_PENDING") -> View:
    """A rich, fully deterministic view (recovery pending, alice holds authority)."""
    b = ViewBuilder("emu (snapshot fixture)")
    b.banner = "LOOPBACK EMULATOR started by the console (real time); it stops on quit"
    b.uart = "agent 2048/5120 B in/out"
    b.bench = "ok (127.0.0.1:40000)"
    b.dtls = "up AES-128-GCM"
    b.identity = "alice"
    b.last_authority_request_s = 5.0
    b.drive = Twist(0.3, -0.1, 0.5)
    for i in range(30):
        t = _telemetry()
        b.on_telemetry(cp.Telemetry(**{**vars(t), "seq": t.seq + i,
                                       "range_m": 0.5 + 0.1 * (i % 12) if i % 7 else math.nan}),
                       9.0 + i * 0.033, "dtls")
    gt: dict[str, Any] = {
        "now_us": 6_000_000, "download_mode": False, "provisioned": True,
        "motors": [{"drive": d} for d in (0.42, -0.42, 0.1, -1.0)],
        "wheel_speeds_radps": [12.5, -12.5, 3.0, -29.9], "motor_power": True,
        "relay": [
            {"channel": "K1", "coil_commanded": True, "main_closed": True, "failure": "none"},
            {"channel": "K2", "coil_commanded": False, "main_closed": True, "failure": "welded"},
        ],
        "ina219_true_current_a": 0.42, "battery_v": 7.38,
        "pose": {"x_m": 0.0, "y_m": 0.0, "yaw_rad": 1.5}, "obstacle_m": 1.25,
        "button_pressed": False,
        "safety": {
            "state": state, "reason": "safety_reset requested",
            "recovery_deadline_us": 13_400_000 if state == "SAFETY_RECOVERY_PENDING" else None,
            "speed_limit_mps": 0.8, "effective_speed_limit_mps": 0.4,
            "relay_fault_count": 1, "relay_fault_latched": False, "temperature_c": 72.5,
            "thermal_warning": True, "nfault": [False, True],
            "last_command": {"source": "dtls:alice", "vx": 0.3, "vy": -0.1, "wz": 0.5},
        },
    }
    b.on_ground_truth(gt, 10.0)
    return b.build(10.0)


class FixedBackend:
    """The Backend protocol over a frozen view and log; records submitted actions."""

    def __init__(self, view: View | None = None) -> None:
        self._view = view or fixed_view()
        self.log = EventLog()
        self._fresh: list[LogEntry] = []
        self.submitted: list[tuple[str, dict[str, Any]]] = []
        for t, kind, text in (
            (0.2, "state", "SAFETY_ESTOPPED -> SAFETY_SELF_TEST: boot [firmware]"),
            (0.3, "state", "SAFETY_SELF_TEST -> SAFETY_NORMAL: relay self-test passed"),
            (4.1, "authority", "authority: nobody -> alice"),
            (5.0, "fault", "SAFETY_NORMAL -> SAFETY_DRIVER_FAULT: DRV8833 nFAULT asserted"),
            (6.0, "state", "SAFETY_DRIVER_FAULT -> SAFETY_RECOVERY_PENDING: reset"),
        ):
            self._fresh.append(self.log.add(t, kind, text))
        self.started = False
        self.stopped = False
        self.provision = ProvisionProgress()

    def start(self) -> None:
        self.started = True

    def stop(self) -> None:
        self.stopped = True

    def view(self) -> View:
        return self._view

    def submit(self, action: str, **args: Any) -> None:
        self.submitted.append((action, args))

    def new_log_entries(self) -> list[LogEntry]:
        fresh, self._fresh = self._fresh, []
        return fresh

    def provision_status(self) -> ProvisionProgress:
        return self.provision
