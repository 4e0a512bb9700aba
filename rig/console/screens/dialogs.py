"""The console's dialogs: help, speed limit, fault injection and provisioning.

Each screen is handed the backend as a :class:`DialogBackend` (a typed interface, so the
screens never import the app) and posts actions through it; it never talks to a socket and
must not know which target kind is behind the backend.
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Vertical, VerticalScroll
from textual.screen import ModalScreen
from textual.widgets import Input, Label, OptionList, ProgressBar, Static
from textual.widgets.option_list import Option

from rig.console.model import ProvisionProgress, SpeedLimitInputError, parse_speed_limit


class DialogBackend(Protocol):
    """What the dialogs need of the console's backend."""

    def submit(self, action: str, **args: Any) -> None: ...

    def provision_status(self) -> ProvisionProgress: ...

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
        lines = ["[b]rig console: every key[/b] (up/down scrolls, escape closes)", ""]
        lines += [f"[b]{key:>6}[/b]  {what}" for key, what in self.rows]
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

    def __init__(self, backend: DialogBackend) -> None:
        super().__init__()
        self.backend = backend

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
        self.backend.submit(op, **args)


class ProvisionScreen(ModalScreen[None]):
    """provision-keys from the console: operators, Wi-Fi (password masked, never shown or
    logged) and a speed limit; enter in any field starts."""

    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape", "dismiss", "close")]

    def __init__(self, backend: DialogBackend) -> None:
        super().__init__()
        self.backend = backend

    def compose(self) -> ComposeResult:
        with Vertical(id="prov-box", classes="dialog"):
            yield Label("provision-keys via the ROM port (keys never shown); enter starts")
            yield Input(placeholder="operators, comma separated: alice, bob", id="prov-operators")
            yield Input(placeholder="Wi-Fi SSID (optional)", id="prov-ssid")
            yield Input(placeholder="Wi-Fi password (8-63 characters)", password=True,
                        id="prov-password")
            yield Input(placeholder="speed limit m/s (optional, e.g. 0.8)", id="prov-limit")
            yield Label("", id="prov-error")
            yield ProgressBar(total=100, show_eta=False, id="prov-bar")
            yield Static("", id="prov-log")

    def on_mount(self) -> None:
        _steady_cursor(self)
        self.set_interval(0.1, self._refresh)

    def _value(self, field_id: str) -> str:
        return self.query_one(f"#{field_id}", Input).value

    def on_input_changed(self, event: Input.Changed) -> None:
        self.query_one("#prov-error", Label).update("")

    def on_input_submitted(self, event: Input.Submitted) -> None:
        try:
            args = provision_args(self._value("prov-operators"), self._value("prov-ssid"),
                                  self._value("prov-password"), self._value("prov-limit"))
        except ProvisionInputError as exc:
            self.query_one("#prov-error", Label).update(str(exc))
            return
        self.backend.submit("provision", **args)

    def _refresh(self) -> None:
        p = self.backend.provision_status()
        bar = self.query_one("#prov-bar", ProgressBar)
        if p.total:
            bar.update(total=p.total, progress=p.done)
        lines = p.lines[-4:]
        if p.phase:
            lines.append(f"{p.phase}: {p.done}/{p.total} bytes")
        if p.error:
            lines.append(f"FAILED: {p.error}")
        elif p.finished:
            lines.append("done: the board reboots into the new settings")
        self.query_one("#prov-log", Static).update("\n".join(lines))


def _dialog_words(message: str) -> str:
    """provision-keys' messages name its options; the dialog has fields."""
    message = message.split(" (or --wifi-password-file")[0]
    return message.replace("--wifi-password", "the password").replace("--wifi-ssid", "the SSID")


class ProvisionInputError(ValueError):
    """What was typed into the provisioning dialog cannot be provisioned (never echoes the
    password)."""


def provision_args(operators: str, ssid: str, password: str, limit: str) -> dict[str, Any]:
    """The dialog's fields -> the backend's ``provision`` arguments, checked as provision-keys
    checks them; the message says what is wrong without repeating the password."""
    from provisioning.errors import ValidationError
    from provisioning.validate import validate_speed_limit, validate_wifi

    args: dict[str, Any] = {"operators": [n.strip() for n in operators.split(",") if n.strip()]}
    try:
        wifi = validate_wifi(ssid or None, password or None)
    except ValidationError as exc:
        raise ProvisionInputError(_dialog_words(str(exc))) from None
    if wifi is not None:
        args["wifi_ssid"], args["wifi_password"] = wifi
    if limit.strip():
        try:
            mps = parse_speed_limit(limit)
            args["speed_limit_mm_s"] = validate_speed_limit(mps)
        except (SpeedLimitInputError, ValidationError) as exc:
            raise ProvisionInputError(str(exc)) from None
    return args
