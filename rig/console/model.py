"""The console's state: what the screen shows, built from bench ground truth and telemetry.

Pure data and arithmetic (no sockets, no Textual, no clock of its own: callers pass times),
so the rendering and the snapshot tests share one deterministic source. It must not know
how the data was fetched nor how it is drawn.
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from firmware_ref.config import DEFAULT_CONFIG, FirmwareConfig
from firmware_ref.safety.clamp import SpeedLimitError, validate_speed_limit
from rig.links import control_codec as cp

NO_COMMAND_AGE_MS = 0xFFFFFFFF
CMD_TIMEOUT_MS = DEFAULT_CONFIG.cmd_vel_timeout_us / 1000
RECOVERY_WINDOW_S = 10.0
AUTHORITY_IDLE_S = 30.0
LINEAR_STEP_MPS = 0.1
ANGULAR_STEP_RADPS = 0.5
MAX_ANGULAR_RADPS = 3.0
RANGE_HISTORY = 120
LOG_LIMIT = 2000
MOTOR_NAMES = ("FL", "FR", "RL", "RR")
# uptime stepping back this far is a reboot, not a late datagram
REBOOT_STEP_BACK_US = 1_000_000


class SpeedLimitInputError(ValueError):
    """The speed limit typed into the dialog is not usable."""


def parse_speed_limit(text: str) -> float:
    """A speed limit in m/s as typed; refuses what the firmware would refuse, with the reason."""
    try:
        value = float(text.strip())
    except ValueError:
        shown = text.strip()[:20]
        raise SpeedLimitInputError(f"{shown!r} is not a number; type m/s, e.g. 0.5") from None
    try:
        return validate_speed_limit(value)
    except SpeedLimitError as exc:
        raise SpeedLimitInputError(str(exc)) from None


# -- driving ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Twist:
    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0

    @property
    def is_zero(self) -> bool:
        return self.vx == 0.0 and self.vy == 0.0 and self.wz == 0.0

    def describe(self) -> str:
        return f"vx {self.vx:+.2f} vy {self.vy:+.2f} wz {self.wz:+.2f}"


# key -> (axis, sign): terminals report no key release, so a key steps the twist (hold = the
# terminal's auto-repeat keeps stepping) and the twist is held and re-sent until STOP.
DRIVE_KEYS: dict[str, tuple[str, int]] = {
    "forward": ("vx", +1),
    "back": ("vx", -1),
    "left": ("vy", +1),
    "right": ("vy", -1),
    "rotate_left": ("wz", +1),
    "rotate_right": ("wz", -1),
}


def step_twist(twist: Twist, move: str, speed_limit_mps: float) -> Twist:
    """``twist`` after one press of the drive key ``move`` (see :data:`DRIVE_KEYS`)."""
    axis, sign = DRIVE_KEYS[move]
    if axis == "wz":
        wz = _clamp(round(twist.wz + sign * ANGULAR_STEP_RADPS, 3), MAX_ANGULAR_RADPS)
        return replace(twist, wz=wz)
    cap = max(speed_limit_mps, LINEAR_STEP_MPS)
    value = _clamp(round(getattr(twist, axis) + sign * LINEAR_STEP_MPS, 3), cap)
    return replace(twist, **{axis: value})


def _clamp(value: float, bound: float) -> float:
    return max(-bound, min(bound, value))


# -- the event log ------------------------------------------------------------------------

_SECRET_RE = re.compile(r"(?i)\b(psk|key|password|passphrase|secret)\b\s*[=:]\s*\S+")
_HEX_RE = re.compile(r"\b[0-9a-fA-F]{32,}\b")


def redact(text: str) -> str:
    """Removes anything shaped like key material before it reaches the screen or a file."""
    text = _SECRET_RE.sub(lambda m: f"{m.group(1)}=<redacted>", text)
    return _HEX_RE.sub("<redacted>", text)


@dataclass(frozen=True)
class LogEntry:
    t_s: float  # console time (seconds since it started)
    kind: str  # state, fault, authority, action, reply, link, provision, error
    text: str

    def line(self) -> str:
        return f"{self.t_s:9.3f}  {self.kind:<9} {self.text}"

    def short(self) -> str:
        """The on-screen form: the kind shows as colour, not a column."""
        return f"{self.t_s:7.1f} {self.text}"


class EventLog:
    """The console's log; every entry is redacted on the way in."""

    def __init__(self, limit: int = LOG_LIMIT) -> None:
        self.entries: deque[LogEntry] = deque(maxlen=limit)

    def add(self, t_s: float, kind: str, text: str) -> LogEntry:
        entry = LogEntry(t_s, kind, redact(text))
        self.entries.append(entry)
        return entry

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        p.write_text("".join(e.line() + "\n" for e in self.entries), encoding="utf-8")
        return p


def describe_bench_event(event: dict[str, Any]) -> tuple[str, str]:
    """A bench API ``events`` entry as (kind, text) for the log."""
    to = str(event.get("to", "?"))
    kind = "fault" if to in FAULT_STATES else "state"
    src = event.get("source") or "?"
    detail = f" ({event['detail']})" if event.get("detail") else ""
    text = f"{event.get('from', '?')} -> {to}: {event.get('reason', '?')} (by {src}){detail}"
    return kind, text


FAULT_STATES = frozenset(
    {"SAFETY_DRIVER_FAULT", "SAFETY_THERMAL_SHUTDOWN", "SAFETY_RELAY_FAULT"}
)


def seq_gap(last: int, seq: int) -> int:
    """Datagrams missing between ``last`` and ``seq`` (modulo the seq space); a duplicate or
    a late, reordered datagram (a step back) is no gap."""
    step = (seq - last) & cp.MAX_SEQ
    return step - 1 if 0 < step <= cp.MAX_SEQ // 2 else 0


def words(fields: dict[str, Any]) -> str:
    """``{"kind": "relay", "channel": "K1", "mode": "welded"}`` -> ``relay channel K1 mode
    welded``: bench API arguments and results as the log and palette show them."""
    parts: list[str] = []
    for key, value in fields.items():
        if value is None:
            continue
        text = _word(value)
        parts.append(text if key == "kind" else f"{key.replace('_', ' ')} {text}")
    return " ".join(parts)


def _word(value: object) -> str:
    if isinstance(value, dict):
        return words(value)
    if isinstance(value, list | tuple):
        return ", ".join(_word(v) for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return str(value).replace("_", " ")


@dataclass
class ProvisionProgress:
    """What the provisioning dialog shows (never a key or password)."""

    phase: str = ""
    done: int = 0
    total: int = 0
    lines: list[str] = field(default_factory=list)
    finished: bool = False
    error: str = ""


# -- the view -------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinkView:
    target: str = "?"
    uart: str = "?"
    dtls: str = "no credentials"
    identity: str = ""
    authority_holder: str = ""
    holds_authority: bool = False
    authority_idle_left_s: float | None = None
    telemetry_hz: float = 0.0
    telemetry_source: str = "none"
    telemetry_gaps: int = 0
    robot_drops: int = 0
    sessions: int = 0
    bench: str = "?"
    rosbridge: str = ""  # the companion's clients, when one runs beside the board
    shadow: str = ""  # rig console --shadow: the live shadow's verdict (rig.oracle.live)


@dataclass(frozen=True)
class View:
    """Everything the main screen shows, at one instant."""

    t_s: float = 0.0
    banner: str = ""
    state: str = "UNKNOWN"
    reason: str = ""
    transition_source: str = ""
    recovery_left_s: float | None = None
    download_mode: bool = False
    provisioned: bool | None = None
    links: LinkView = field(default_factory=LinkView)
    motor_duty: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    wheel_radps: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    motor_power: bool | None = None
    speed_limit_mps: float | None = None
    effective_limit_mps: float | None = None
    drive: Twist = field(default_factory=Twist)
    last_command: str = "none"
    last_cmd_age_ms: float | None = None
    cmd_timed_out: bool = False
    range_m: float | None = None
    range_history: tuple[float, ...] = ()
    heading_deg: float | None = None
    yaw_deg: float | None = None
    current_a: float | None = None
    bus_voltage_v: float | None = None
    temperature_c: float | None = None
    thermal_warning: bool = False
    relays: tuple[tuple[str, str], ...] = ()
    relay_faults: str = ""
    nfault: tuple[str, ...] = ()
    button_pressed: bool | None = None
    busy: str = ""


class ViewBuilder:
    """Folds ground truth, telemetry and the console's own actions into :class:`View`s."""

    def __init__(self, target: str, config: FirmwareConfig = DEFAULT_CONFIG) -> None:
        self.config = config
        self.target = target
        self.banner = ""
        self.gt: dict[str, Any] | None = None
        self.gt_t_s = 0.0
        self.telemetry: cp.Telemetry | None = None
        self.telemetry_t_s = 0.0
        self.telemetry_source = "none"
        self._arrivals: deque[float] = deque(maxlen=64)
        self._last_seq: int | None = None
        self.telemetry_gaps = 0
        self.reboots = 0
        self.ranges: deque[float] = deque(maxlen=RANGE_HISTORY)
        self.dtls = "no credentials"
        self.identity = ""
        self.holds_authority = False
        self.last_authority_request_s: float | None = None
        self.uart = "?"
        self.bench = "?"
        self.rosbridge = ""
        self.shadow = ""
        self.drive = Twist()
        self.busy = ""

    def on_ground_truth(self, gt: dict[str, Any], now_s: float) -> None:
        self.gt = gt
        self.gt_t_s = now_s

    def on_telemetry(self, t: cp.Telemetry, now_s: float, source: str) -> None:
        prev = self.telemetry
        if prev is not None and t.uptime_us + REBOOT_STEP_BACK_US < prev.uptime_us:
            # the board rebooted: its seq starts again, which is no gap (the difference
            # would wrap to ~2**32 in unsigned arithmetic)
            self.reboots += 1
            self._last_seq = None
        if self._last_seq is not None and source == self.telemetry_source:
            self.telemetry_gaps += seq_gap(self._last_seq, t.seq)
        self._last_seq = t.seq
        self.telemetry_source = source
        self.telemetry = t
        self.telemetry_t_s = now_s
        self._arrivals.append(now_s)
        self.ranges.append(t.range_m if math.isfinite(t.range_m) else math.nan)

    def telemetry_rate(self, now_s: float, window_s: float = 2.0) -> float:
        """Arrivals per second over the last ``window_s`` (intervals, not a count, so a
        steady 20 Hz reads 20.0 rather than flickering between 19 and 21)."""
        recent = [a for a in self._arrivals if now_s - a <= window_s]
        if len(recent) < 2 or recent[-1] <= recent[0]:
            return 0.0
        return (len(recent) - 1) / (recent[-1] - recent[0])

    def build(self, now_s: float) -> View:
        gt = self.gt
        t = self.telemetry if self.telemetry is not None and now_s - self.telemetry_t_s < 2.0 \
            else None
        safety = (gt or {}).get("safety") or {}
        state = str(safety.get("state") or (t.state.name if t else "UNKNOWN"))
        if gt is not None and gt.get("download_mode"):
            state = "DOWNLOAD_MODE"
        reason = str(safety.get("reason") or (t.reason if t else ""))
        recovery_left: float | None = None
        deadline = safety.get("recovery_deadline_us")
        if state == "SAFETY_RECOVERY_PENDING" and deadline is not None and gt is not None:
            recovery_left = max(0.0, (int(deadline) - int(gt["now_us"])) / 1e6)
        duty: tuple[float, ...]
        if gt is not None and gt.get("motors"):
            duty = tuple(float(m["drive"]) for m in gt["motors"])
        elif t is not None:
            duty = tuple(t.motor_duty)
        else:
            duty = (0.0,) * 4
        if gt is not None and gt.get("wheel_speeds_radps"):
            wheels = tuple(float(w) for w in gt["wheel_speeds_radps"])
        elif t is not None:
            wheels = tuple(t.wheel_radps)
        else:
            wheels = (0.0,) * 4
        age = None
        if t is not None and t.last_cmd_age_ms != NO_COMMAND_AGE_MS:
            age = float(t.last_cmd_age_ms) + (now_s - self.telemetry_t_s) * 1000
        elif safety.get("last_command_age_us") is not None:
            age = float(safety["last_command_age_us"]) / 1000
        last_cmd = self._last_command(safety)
        holder = t.authority_holder if t is not None else ""
        holds = bool(self.identity) and holder == self.identity
        idle_left = None
        if holds and self.last_authority_request_s is not None:
            idle_left = max(0.0, AUTHORITY_IDLE_S - (now_s - self.last_authority_request_s))
        links = LinkView(
            target=self.target,
            uart=self.uart,
            dtls=self.dtls,
            identity=self.identity,
            authority_holder=holder,
            holds_authority=holds,
            authority_idle_left_s=idle_left,
            telemetry_hz=self.telemetry_rate(now_s),
            telemetry_source=self.telemetry_source if t is not None else "none",
            telemetry_gaps=self.telemetry_gaps,
            robot_drops=t.datagrams_dropped if t is not None else 0,
            sessions=t.sessions if t is not None else 0,
            bench=self.bench,
            rosbridge=self.rosbridge,
            shadow=self.shadow,
        )
        range_m: float | None = None
        if gt is not None and gt.get("obstacle_m") is not None:
            range_m = float(gt["obstacle_m"])
        if t is not None:
            range_m = t.range_m if math.isfinite(t.range_m) else None
        pose = (gt or {}).get("pose") or {}
        yaw = math.degrees(float(pose["yaw_rad"])) if "yaw_rad" in pose else None
        temp = safety.get("temperature_c")
        if temp is None and t is not None:
            temp = t.temperature_c
        current = gt.get("ina219_true_current_a") if gt is not None else None
        if current is None and t is not None:
            current = t.current_a
        volts = gt.get("battery_v") if gt is not None else None
        if t is not None:
            volts = t.bus_voltage_v
        relays = tuple(
            (str(r["channel"]), _relay_text(r)) for r in ((gt or {}).get("relay") or ())
        )
        count = safety.get("relay_fault_count")
        relay_faults = ""
        if count is not None:
            relay_faults = f"faults {count}/3" + (" LATCHED" if safety.get("relay_fault_latched")
                                                  else "")
        nfault = _nfault_text(safety)
        limit = safety.get("speed_limit_mps")
        if limit is None and t is not None:
            limit = t.speed_limit_mps
        return View(
            t_s=now_s,
            banner=self.banner,
            state=state,
            reason=reason,
            recovery_left_s=recovery_left,
            download_mode=bool(gt and gt.get("download_mode")),
            provisioned=None if gt is None else bool(gt.get("provisioned")),
            links=links,
            motor_duty=duty,
            wheel_radps=wheels,
            motor_power=None if gt is None else bool(gt.get("motor_power")),
            speed_limit_mps=None if limit is None else float(limit),
            effective_limit_mps=safety.get("effective_speed_limit_mps"),
            drive=self.drive,
            last_command=last_cmd,
            last_cmd_age_ms=age,
            cmd_timed_out=age is not None and age >= CMD_TIMEOUT_MS,
            range_m=range_m,
            range_history=tuple(self.ranges),
            heading_deg=None if t is None else t.heading_deg,
            yaw_deg=yaw,
            current_a=None if current is None else float(current),
            bus_voltage_v=None if volts is None else float(volts),
            temperature_c=None if temp is None else float(temp),
            thermal_warning=bool(safety.get("thermal_warning")),
            relays=relays,
            relay_faults=relay_faults,
            nfault=nfault,
            button_pressed=None if gt is None else bool(gt.get("button_pressed")),
            busy=self.busy,
        )

    def _last_command(self, safety: dict[str, Any]) -> str:
        cmd = safety.get("last_command")
        if isinstance(cmd, dict):
            return (f"{cmd.get('source', '?')}: vx {cmd.get('vx', 0):+.2f} "
                    f"vy {cmd.get('vy', 0):+.2f} wz {cmd.get('wz', 0):+.2f}")
        if not self.drive.is_zero:
            return f"console: {self.drive.describe()}"
        return "none"


def _relay_text(r: dict[str, Any]) -> str:
    coil = "ON" if r.get("coil_commanded") else "off"
    contact = "closed" if r.get("main_closed") else "open"
    failure = r.get("failure") or "none"
    return f"{coil} {contact}" + ("" if failure == "none" else f" !{failure}")


def _nfault_text(safety: dict[str, Any]) -> tuple[str, ...]:
    lines = safety.get("nfault")
    if isinstance(lines, list | tuple) and len(lines) == 2:
        return tuple("FAULT" if active else "ok" for active in lines)
    if "nfault" in safety and lines is None:
        return ("unreadable", "unreadable")
    return ()
