"""The Textual bench console: live safety state, links, motion and sensors, plus controls.

The app redraws from its backend's views on a 20 Hz timer and sends every control as a
queued backend action, so nothing here blocks on I/O. It must not know sockets or wire
formats (see rig.console.backend) nor how views are built (rig.console.model).
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from pathlib import Path
from typing import ClassVar

from rich.text import Text
from textual.app import App, ComposeResult, SystemCommand
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import Footer, RichLog

from rig.console.backend import ACTIONS, Backend
from rig.console.model import LogEntry, View
from rig.console.screens import (
    FAULTS,
    FaultScreen,
    HelpScreen,
    ProvisionScreen,
    SpeedLimitScreen,
)
from rig.console.widgets import LinksPanel, MotionPanel, Panel, SafetyPanel, SensorsPanel

REFRESH_HZ = 20

# key, action, footer label, shown in the footer
KEYS: list[tuple[str, str, str, bool]] = [
    ("w", "forward", "fwd", False),
    ("s", "back", "back", False),
    ("a", "left", "strafe L", False),
    ("d", "right", "strafe R", False),
    ("q", "rotate_left", "rot L", False),
    ("e", "rotate_right", "rot R", False),
    ("space", "stop", "STOP", True),
    ("x", "soft_stop", "soft stop", False),
    ("b", "estop_press", "E-stop", True),
    ("n", "estop_release", "release", False),
    ("r", "reset", "reset", True),
    ("c", "confirm", "confirm", True),
    ("g", "claim", "claim", False),
    ("u", "release", "unclaim", False),
    ("v", "service_relay", "service relay", False),
    ("p", "power_cycle", "power cycle", False),
]
DIALOGS: list[tuple[str, str, str]] = [
    ("l", "speed_limit", "set the speed limit (dialog, validated)"),
    ("f", "faults", "fault injection (relay, nFAULT, thermal, stalled loop)"),
    ("k", "provision", "provisioning (keys, operators, Wi-Fi, speed limit)"),
    ("ctrl+s", "save_log", "save the event log to a file"),
    ("question_mark", "help", "this help screen"),
    ("ctrl+q", "quit", "quit (stops an emulator the console started)"),
]


class ConsoleApp(App[None]):
    """``rig console``."""

    CSS_PATH = "console.tcss"
    TITLE = "rig console"
    # 80 columns hold about seven footer entries: help first, so it is never cut off; the
    # help screen and the command palette (ctrl+p) list every binding
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("question_mark", "help", "help"),
        *(Binding(key, f"send('{action}')", label, show=shown) for key, action, label, shown
          in KEYS),
        Binding("l", "speed_limit", "limit", show=False),
        Binding("f", "faults", "faults"),
        Binding("k", "provision", "keys", show=False),
        Binding("ctrl+s", "save_log", "save log", show=False),
        Binding("ctrl+q", "quit", "quit", show=False, priority=True),
    ]

    def __init__(self, backend: Backend, log_dir: Path | None = None,
                 refresh_hz: float = REFRESH_HZ) -> None:
        super().__init__()
        self.backend = backend
        self.log_dir = log_dir or Path.cwd()
        self.refresh_hz = refresh_hz
        self.frames = 0
        self.last_view: View | None = None
        self.saved_logs: list[Path] = []

    def compose(self) -> ComposeResult:
        yield SafetyPanel(id="safety", title="safety")
        with Horizontal(id="row1"):
            yield LinksPanel(id="links", title="links")
            yield MotionPanel(id="motion", title="motors")
        with Horizontal(id="row2"):
            yield SensorsPanel(id="sensors", title="sensors")
            with Vertical(id="log-box", classes="panel") as box:
                box.border_title = "events"
                yield RichLog(id="log", max_lines=500, wrap=True, markup=False, min_width=20)
        yield Footer()

    def on_mount(self) -> None:
        self.set_interval(1 / self.refresh_hz, self.refresh_view)
        self.refresh_view()
        # the first frame goes out before an emulator process competes for the CPU
        self.call_after_refresh(self.backend.start)

    def on_unmount(self) -> None:
        self.backend.stop()

    def refresh_view(self) -> None:
        if not self.screen_stack:
            # a refresh tick that fired while the app shuts down (its screens are gone): on
            # a busy host it came late enough to raise IndexError out of the app's exit
            return
        view = self.backend.view()
        self.last_view = view
        self.frames += 1
        # the main screen's widgets, even while a dialog is on top (query_one looks there)
        main = self.screen_stack[0]
        for panel in main.query(Panel):
            panel.show(view)
        entries = self.backend.new_log_entries()
        if entries:
            log = main.query_one("#log", RichLog)
            for entry in entries:
                log.write(_log_text(entry))

    # -- actions ------------------------------------------------------------------------------
    def action_send(self, action: str) -> None:
        self.backend.submit(action)

    def action_speed_limit(self) -> None:
        def done(value: float | None) -> None:
            if value is not None:
                self.backend.submit("speed_limit", value=value)

        self.push_screen(SpeedLimitScreen(), done)

    def action_faults(self) -> None:
        self.push_screen(FaultScreen(self.backend))

    def action_provision(self) -> None:
        self.push_screen(ProvisionScreen(self.backend))

    def action_help(self) -> None:
        self.push_screen(HelpScreen(help_rows()))

    def action_save_log(self) -> None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        path = self.log_dir / f"rig-console-{stamp}.log"
        n = 1
        while path.exists():
            n += 1
            path = self.log_dir / f"rig-console-{stamp}-{n}.log"
        try:
            self.backend.log.save(path)
        except OSError as exc:
            self.notify(f"cannot save the log to {path}: {exc.strerror}", severity="error")
            return
        self.saved_logs.append(path)
        self.notify(f"event log saved to {path}")

    def get_system_commands(self, screen: Screen[object]) -> Iterable[SystemCommand]:
        yield from super().get_system_commands(screen)
        for key, action, _, _ in KEYS:
            yield SystemCommand(
                f"{action.replace('_', ' ')} [{_key_name(key)}]", ACTIONS[action],
                lambda a=action: self.backend.submit(a),
            )
        for label, op, args in FAULTS.values():
            how = "clears it through" if op == "fault_clear" else "injects it through"
            yield SystemCommand(f"fault: {label}", f"{how} the bench API (or the fault board)",
                                lambda o=op, a=args: self.backend.submit(o, **a))
        for key, method, what in DIALOGS:
            if method == "quit":
                continue
            yield SystemCommand(f"{method.replace('_', ' ')} [{_key_name(key)}]", what,
                                getattr(self, f"action_{method}"))


def _key_name(key: str) -> str:
    return {"question_mark": "?", "space": "space"}.get(key, key)


def help_rows() -> list[tuple[str, str]]:
    rows = [(_key_name(k), ACTIONS[a]) for k, a, _, _ in KEYS]
    rows += [(_key_name(k), what) for k, _, what in DIALOGS]
    rows.append(("ctrl+p", "command palette: every action by name"))
    return rows


LOG_STYLE = {"fault": "bold red", "state": "yellow", "authority": "cyan", "error": "red",
             "reply": "green", "provision": "magenta"}


def _log_text(entry: LogEntry) -> Text:
    return Text(entry.short(), style=LOG_STYLE.get(entry.kind, ""))
