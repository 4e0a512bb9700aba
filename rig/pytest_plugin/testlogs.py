"""Per-test logs under the report folder (like labgrid's ``--lg-log`` and pytest-embedded's
log directories): for each test, the board's event log, the UART traffic summary, the telemetry
the test read, and (for an emulator the plugin started) the slice of the emulator's log written
while it ran. The report links them from the test's row.

A capture starts after the test's fixtures are set up and stops after its call, so the
baseline reset of the ``target`` fixture is not in it. It reads the target through its bench
API only; a target without one gets the logs it can have (telemetry), never invented ones.
"""

from __future__ import annotations

import enum
import json
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

LOG_DIR = "logs"
UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")
MAX_NAME = 150


def log_folder_name(nodeid: str) -> str:
    """A file-system-safe, readable folder name for a test id (``suites/a.py::t[x]`` ->
    ``suites_a.py__t_x_``), unique per test id in a run."""
    name = UNSAFE.sub("_", nodeid).strip("_") or "test"
    if len(name) > MAX_NAME:  # keep it unique when cut: the tail names the test
        name = f"{name[:60]}...{name[-(MAX_NAME - 63):]}"
    return name


def _plain(value: Any) -> Any:
    if isinstance(value, enum.Enum):
        return value.name
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _diff(before: Any, after: Any) -> Any:
    """Numeric counters as increments over the test; anything else as its value after."""
    if isinstance(before, dict) and isinstance(after, dict):
        return {k: _diff(before.get(k), v) for k, v in after.items()}
    if (isinstance(before, int | float) and isinstance(after, int | float)
            and not isinstance(after, bool)):
        return after - before
    return after


@dataclass
class Capture:
    """One test's capture; ``stop`` writes the files and returns name -> path relative to the
    report folder."""

    target: Any
    listener: Any | None
    emulator_log: Path | None
    events_since: int = 0
    counters_before: dict[str, Any] = field(default_factory=dict)
    log_offset: int = 0
    telemetry: list[dict[str, Any]] = field(default_factory=list)
    _plain_receive: Callable[..., Any] | None = None

    @classmethod
    def start(cls, target: Any, listener: Any | None, emulator_log: Path | None) -> Capture:
        cap = cls(target, listener, emulator_log)
        if target is not None and target.is_emulator:
            actions = target.actions
            cap.counters_before = actions.counters()
            events = actions.events(0)
            cap.events_since = max((int(e.get("seq", 0)) for e in events), default=0)
        if emulator_log is not None and emulator_log.exists():
            cap.log_offset = emulator_log.stat().st_size
        if listener is not None:
            cap._tee(listener)
        return cap

    def _tee(self, listener: Any) -> None:
        plain = listener.receive
        self._plain_receive = plain

        def receive(*args: Any, **kwargs: Any) -> Any:
            got = plain(*args, **kwargs)
            if got is not None:
                self.telemetry.append(_plain(asdict(got)))
            return got

        listener.receive = receive

    def stop(self, report_dir: Path, nodeid: str) -> dict[str, str]:
        if self.listener is not None and self._plain_receive is not None:
            self.listener.receive = self._plain_receive
        folder = report_dir / LOG_DIR / log_folder_name(nodeid)
        folder.mkdir(parents=True, exist_ok=True)
        written: dict[str, str] = {}

        def put(name: str, text: str) -> None:
            (folder / name).write_text(text)
            written[name] = str((folder / name).relative_to(report_dir))

        if self.target is not None and self.target.is_emulator:
            actions = self.target.actions
            events = [e for e in actions.events(self.events_since)
                      if int(e.get("seq", 0)) > self.events_since]
            put("events.jsonl", "".join(json.dumps(e, default=str) + "\n" for e in events))
            after = actions.counters()
            uart = {"during_test": _diff(self.counters_before.get("uart", {}),
                                         after.get("uart", {})),
                    "rx_bytes_during_test": _diff(self.counters_before.get("uart_rx_bytes", 0),
                                                  after.get("uart_rx_bytes", 0)),
                    "boots_during_test": _diff(self.counters_before.get("boots", 0),
                                               after.get("boots", 0)),
                    "after": after.get("uart", {})}
            put("uart.json", json.dumps(uart, indent=1, default=str) + "\n")
        if self.listener is not None:
            put("telemetry.jsonl",
                "".join(json.dumps(t, default=str) + "\n" for t in self.telemetry))
        if self.emulator_log is not None and self.emulator_log.exists():
            with self.emulator_log.open("rb") as log:
                log.seek(self.log_offset)
                put("emulator.log", log.read().decode("utf-8", "replace"))
        return written
