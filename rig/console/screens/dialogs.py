"""The console's dialogs: help, speed limit, fault injection and provisioning.

Each screen posts actions through the app's backend and never talks to a socket itself; it
must not know which target kind is behind the backend.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Vertical, VerticalScroll
from textual.screen import ModalScreen
from textual.widgets import Input, Label, OptionList, ProgressBar, Static
from textual.widgets.option_list import Option

from rig.console.model import SpeedLimitInputError, parse_speed_limit

if TYPE_CHECKING:
    from rig.console.app import ConsoleApp

# id -> (label, bench API op, args)
FAULTS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "relay_k1_open": ("relay K1 stuck open", "fault", {"kind": "relay", "channel": "K1",
                                                       "mode": "stuck_open"}),
    "relay_k2_welded": ("relay K2 welded", "fault", {"kind": "relay", "channel": "K2",
                                                     "mode": "welded"}),
    "relay_clear": ("relay: heal both channels", "fault_clear", {"kind": "relay"}),
    "nfault_front": ("nFAULT front driver (until cleared)", "fault", {"kind": "nfault",
                                                                      "driver": "front"}),
    "nfault_rear_glitch": ("nFAULT rear, 2-cycle glitch (ignored)", "fault",
                           {"kind": "nfault", "driver": "rear", "cycles": 2}),
    "nfault_clear": ("nFAULT: clear both lines", "fault_clear", {"kind": "nfault"}),
    "thermal": ("thermal: +4 A motor current (heats to shutdown)", "fault",
                {"kind": "current", "amps": 4.0}),
    "thermal_clear": ("thermal: remove the extra current", "fault_clear", {"kind": "current"}),
    "stall": ("stall the control loop 1200 ms (watchdog)", "fault", {"kind": "stall",
                                                                      "ms": 1200.0}),
}


def _steady_cursor(screen: ModalScreen[Any]) -> None:
    """No cursor blink headless: a snapshot must not depend on the blink phase."""
    if screen.app.is_headless:
        for field in screen.query(Input):
            field.cursor_blink = False


class HelpScreen(ModalScreen[None]):
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape,q,question_mark", "dismiss", "close")]

    def __init__(self, rows: list[tuple[str, str]]) -> None:
        super().__init__()
        self.rows = rows

    def compose(self) -> ComposeResult:
        lines = ["[b]rig console: keys[/b]", ""]
        lines += [f"[b]{key:>9}[/b]  {what}" for key, what in self.rows]
        lines += ["", "Driving: each key press steps the twist (hold = the terminal's key "
                  "repeat keeps stepping); the twist is re-sent at 10 Hz until [b]space[/b]. "
                  "Terminals report no key release.", "", "escape closes this screen"]
        with VerticalScroll(id="help-box", classes="dialog"):
            yield Static("\n".join(lines), id="help-text", markup=True)


class SpeedLimitScreen(ModalScreen[float | None]):
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape", "cancel", "cancel")]

    def compose(self) -> ComposeResult:
        with Vertical(id="limit-box", classes="dialog"):
            yield Label("Speed limit in m/s (0.001 .. 1.2), enter to set, escape to cancel")
            yield Input(placeholder="e.g. 0.5", id="limit-input")
            yield Label("", id="limit-error")

    def on_mount(self) -> None:
        _steady_cursor(self)

    def on_input_changed(self, event: Input.Changed) -> None:
        self.query_one("#limit-error", Label).update("")

    def on_input_submitted(self, event: Input.Submitted) -> None:
        try:
            value = parse_speed_limit(event.value)
        except SpeedLimitInputError as exc:
            self.query_one("#limit-error", Label).update(str(exc))
            return
        self.dismiss(value)

    def action_cancel(self) -> None:
        self.dismiss(None)


class FaultScreen(ModalScreen[None]):
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape", "dismiss", "close")]

    def compose(self) -> ComposeResult:
        with Vertical(id="fault-box", classes="dialog"):
            yield Label("Fault injection (bench API): enter applies, escape closes")
            yield OptionList(*(Option(label, id=fid) for fid, (label, _, _) in FAULTS.items()),
                             id="fault-list")

    def on_option_list_option_selected(self, event: OptionList.OptionSelected) -> None:
        fid = event.option.id
        if fid is None:
            return
        _, op, args = FAULTS[fid]
        app: ConsoleApp = self.app  # type: ignore[assignment]
        app.backend.submit(op, **args)


class ProvisionScreen(ModalScreen[None]):
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape", "dismiss", "close")]

    def compose(self) -> ComposeResult:
        with Vertical(id="prov-box", classes="dialog"):
            yield Label("provision-keys via the ROM port; keys are never shown")
            yield Label("operator names, comma separated (optional); enter starts:")
            yield Input(placeholder="alice, bob", id="prov-operators")
            yield ProgressBar(total=100, show_eta=False, id="prov-bar")
            yield Static("", id="prov-log")

    def on_mount(self) -> None:
        _steady_cursor(self)
        self.set_interval(0.1, self._refresh)

    def on_input_submitted(self, event: Input.Submitted) -> None:
        names = [n.strip() for n in event.value.split(",") if n.strip()]
        app: ConsoleApp = self.app  # type: ignore[assignment]
        app.backend.submit("provision", operators=names)

    def _refresh(self) -> None:
        app: ConsoleApp = self.app  # type: ignore[assignment]
        status_fn = getattr(app.backend, "provision_status", None)
        if status_fn is None:
            return
        p = status_fn()
        bar = self.query_one("#prov-bar", ProgressBar)
        if p.total:
            bar.update(total=p.total, progress=p.done)
        lines = p.lines[-8:]
        if p.phase:
            lines.append(f"{p.phase}: {p.done}/{p.total} bytes")
        if p.error:
            lines.append(f"FAILED: {p.error}")
        elif p.finished:
            lines.append("done: the board reboots into the new settings")
        self.query_one("#prov-log", Static).update("\n".join(lines))
