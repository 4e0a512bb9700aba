"""The console's panels: each turns a :class:`~rig.console.model.View` into rich text.

Rendering only; a panel redraws when its part of the view changed (idle CPU stays low). It
must not know where the view came from (bench API, telemetry, a snapshot fixture).
"""

from __future__ import annotations

import math
from collections.abc import Hashable

from rich.text import Text
from textual.widgets import Static

from firmware_ref.config import DEFAULT_CONFIG
from rig.console.model import CMD_TIMEOUT_MS, MOTOR_NAMES, RANGE_HISTORY, View

SPARK = " ▁▂▃▄▅▆▇█"
STATE_STYLE = {
    "SAFETY_NORMAL": "bold black on green",
    "SAFETY_ESTOPPED": "bold white on red",
    "SAFETY_RECOVERY_PENDING": "bold black on yellow",
    "SAFETY_SELF_TEST": "bold black on cyan",
    "SAFETY_DRIVER_FAULT": "bold white on magenta",
    "SAFETY_THERMAL_SHUTDOWN": "bold white on dark_orange3",
    "SAFETY_RELAY_FAULT": "bold white on dark_red",
    "DOWNLOAD_MODE": "bold black on bright_blue",
}


def signed_bar(value: float, half: int = 8) -> Text:
    """A bar centred on zero: left for reverse, right for forward, |value| <= 1."""
    v = max(-1.0, min(1.0, value)) if math.isfinite(value) else 0.0
    n = min(half, max(1, round(abs(v) * half))) if v != 0 else 0
    left = "·" * (half - (n if v < 0 else 0)) + ("█" * n if v < 0 else "")
    right = ("█" * n if v > 0 else "") + "·" * (half - (n if v > 0 else 0))
    text = Text()
    text.append(left, style="red" if v < 0 else "dim")
    text.append("|", style="bold")
    text.append(right, style="green" if v > 0 else "dim")
    return text


def sparkline(values: tuple[float, ...], width: int, top: float = 4.0) -> str:
    """Ultrasonic history; a gap (nothing in range) is a blank column."""
    out = []
    for v in values[-width:]:
        if not math.isfinite(v):
            out.append(" ")
        else:
            out.append(SPARK[1 + min(7, int(max(0.0, v) / top * 7.999))])
    return "".join(out).rjust(width)


def _r(value: float | None, digits: int) -> float | None:
    return None if value is None or not math.isfinite(value) else round(value, digits)


def _deg(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else value % 360.0


def _num(value: float | None, fmt: str, unit: str = "") -> str:
    return "  --" if value is None or not math.isfinite(value) else f"{value:{fmt}}{unit}"


class Panel(Static):
    """A Static that redraws only when its key changes."""

    def __init__(self, *, id: str, title: str) -> None:
        super().__init__(id=id, classes="panel")
        self.border_title = title
        self._key: Hashable = None

    def show(self, view: View) -> None:
        key = self.key(view)
        if key != self._key:
            self._key = key
            self.update(self.render_view(view))

    def key(self, view: View) -> Hashable:
        return view

    def render_view(self, view: View) -> Text:
        raise NotImplementedError


class SafetyPanel(Panel):
    def key(self, view: View) -> Hashable:
        left = None if view.recovery_left_s is None else round(view.recovery_left_s, 1)
        return (view.state, view.reason, left, view.banner, view.busy, view.button_pressed)

    def render_view(self, view: View) -> Text:
        style = STATE_STYLE.get(view.state, "bold white on grey30")
        t = Text()
        t.append(f"  {view.state.removeprefix('SAFETY_')}  ", style=style)
        if view.recovery_left_s is not None:
            t.append(f"  confirm within {view.recovery_left_s:4.1f} s (c)", style="bold yellow")
        t.append("\n")
        t.append("reason: ", style="dim")
        t.append(view.reason or "-")
        button = {None: "?", True: "PRESSED", False: "released"}[view.button_pressed]
        t.append("   E-stop button ", style="dim")
        t.append(button, style="bold red" if view.button_pressed else "")
        if view.busy:
            t.append(f"   [{view.busy}]", style="bold cyan")
        t.append("\n")
        t.append(view.banner, style="italic cyan")
        return t


class LinksPanel(Panel):
    def key(self, view: View) -> Hashable:
        lk = view.links
        idle = None if lk.authority_idle_left_s is None else int(lk.authority_idle_left_s)
        return (lk.uart, lk.dtls, lk.identity, lk.authority_holder, idle,
                round(lk.telemetry_hz), lk.telemetry_source, lk.telemetry_gaps, lk.robot_drops,
                lk.sessions, lk.bench, lk.target, lk.rosbridge, lk.shadow)

    def render_view(self, view: View) -> Text:
        lk = view.links
        t = Text()
        t.append("bench ", style="dim")
        t.append(f"{lk.bench}\n")
        t.append("UART  ", style="dim")
        t.append(f"{lk.uart}\n")
        t.append("DTLS  ", style="dim")
        t.append(f"{lk.dtls}\n")
        if lk.identity:
            t.append("id    ", style="dim")
            t.append(f"{lk.identity}\n")
        t.append("auth  ", style="dim")
        if lk.holds_authority:
            idle = lk.authority_idle_left_s
            t.append("this console", style="bold green")
            if idle is not None:
                t.append(f", idle {idle:.0f} s left")
        elif lk.authority_holder:
            t.append(f"{lk.authority_holder}", style="yellow")
        else:
            t.append("free")
        t.append("\n")
        t.append("telem ", style="dim")
        t.append(f"{lk.telemetry_hz:4.0f} Hz {lk.telemetry_source}, sessions {lk.sessions}\n")
        t.append("drops ", style="dim")
        t.append(f"robot {lk.robot_drops}, telemetry gaps {lk.telemetry_gaps}")
        if lk.rosbridge:
            t.append("\nrosbr ", style="dim")
            t.append(lk.rosbridge)
        if lk.shadow:
            t.append("\nshadow ", style="dim")
            t.append(lk.shadow, style="bold red" if lk.shadow.startswith("DIVERGED") else "")
        return t


class MotionPanel(Panel):
    def key(self, view: View) -> Hashable:
        age = _r(view.last_cmd_age_ms, -1)
        return (tuple(_r(d, 2) for d in view.motor_duty),
                tuple(_r(w, 1) for w in view.wheel_radps), view.motor_power,
                view.speed_limit_mps, view.effective_limit_mps, view.drive, view.last_command,
                age, view.cmd_timed_out)

    def render_view(self, view: View) -> Text:
        t = Text()
        for name, duty, wheel in zip(MOTOR_NAMES, view.motor_duty, view.wheel_radps, strict=False):
            t.append(f"{name} ")
            t.append_text(signed_bar(duty, 5))
            t.append(f" {duty:+.2f} {wheel:+5.1f} rad/s\n")
        power = {None: "?", True: "on", False: "OFF"}[view.motor_power]
        t.append("limit ", style="dim")
        t.append(f"{_num(view.speed_limit_mps, '.2f')} m/s")
        if view.effective_limit_mps is not None and view.effective_limit_mps != \
                view.speed_limit_mps:
            t.append(f" (eff {view.effective_limit_mps:.2f})", style="yellow")
        t.append(f"  power {power}\n")
        t.append("drive ", style="dim")
        t.append(view.drive.describe() + "\n")
        t.append("cmd   ", style="dim")
        if view.last_cmd_age_ms is None:
            t.append("no command yet")
        else:
            age = view.last_cmd_age_ms
            style = "bold red" if view.cmd_timed_out else "green"
            t.append(f"age {min(age, 99999):5.0f}/{CMD_TIMEOUT_MS:.0f} ms", style=style)
            t.append(" TIMED OUT" if view.cmd_timed_out else " ok", style=style)
        return t


class SensorsPanel(Panel):
    def key(self, view: View) -> Hashable:
        # the sparkline as drawn, not the raw history: redraw only when a column changes
        return (sparkline(view.range_history, self._spark_width()), _r(view.range_m, 2),
                _r(view.heading_deg, 0),
                _r(view.yaw_deg, 0), _r(view.current_a, 2), _r(view.bus_voltage_v, 1),
                _r(view.temperature_c, 1), view.thermal_warning, view.relays,
                view.relay_faults, view.nfault, view.button_pressed)

    def _spark_width(self) -> int:
        return max(8, min(RANGE_HISTORY, self.content_size.width - 14))

    def render_view(self, view: View) -> Text:
        cfg = DEFAULT_CONFIG
        t = Text()
        t.append("range ", style="dim")
        t.append(f"{_num(view.range_m, '4.2f', ' m')} ")
        t.append(sparkline(view.range_history, self._spark_width()), style="cyan")
        t.append("\n")
        t.append("IMU   ", style="dim")
        t.append(f"heading {_num(_deg(view.heading_deg), '5.1f', '°')}  "
                 f"yaw {_num(view.yaw_deg, '5.1f', '°')}\n")
        t.append("power ", style="dim")
        t.append(f"{_num(view.current_a, '5.2f', ' A')}  {_num(view.bus_voltage_v, '4.1f', ' V')}"
                 f"  (OC {cfg.overcurrent_limit_a:.0f} A)\n")
        temp = view.temperature_c
        style = "green"
        if temp is not None and temp >= cfg.thermal_critical_c:
            style = "bold red"
        elif view.thermal_warning or (temp is not None and temp >= cfg.thermal_warning_c):
            style = "bold yellow"
        t.append("temp  ", style="dim")
        t.append(_num(temp, "5.1f", " C"), style=style)
        t.append(f"  warn {cfg.thermal_warning_c:.0f} crit {cfg.thermal_critical_c:.0f}\n")
        t.append("relay ", style="dim")
        for name, text in view.relays:
            t.append(f"{name} ")
            t.append(text + " ", style="red" if "!" in text else "")
        t.append("\n")
        t.append("      ", style="dim")
        if view.relay_faults:
            t.append(view.relay_faults + "  ", style="red" if "LATCHED" in view.relay_faults
                     else "")
        t.append("nFAULT ", style="dim")
        if view.nfault:
            t.append(f"{view.nfault[0]}/{view.nfault[1]}",
                     style="red" if any(n != "ok" for n in view.nfault) else "")
        else:
            t.append("?")
        return t
