"""`rig telemetry`: listen on the UDP telemetry port, print decoded datagrams or their rate.

A thin shell over rig.links.telemetry.TelemetryListener; knows nothing of the firmware.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

import click

from firmware_ref.net.udp_plain import TELEMETRY_PORT
from rig.commands._target import is_emulator, resolve_target, target_option
from rig.commands._wire import f32
from rig.errors import UserError
from rig.links import control_codec as cp
from rig.links.telemetry import TelemetryListener


class NoTelemetry(UserError):
    """Nothing arrived on the telemetry port."""


def describe_telemetry(t: cp.Telemetry) -> str:
    duty = " ".join(f"{d:+.2f}" for d in t.motor_duty)
    holder = t.authority_holder or "nobody"
    rng = "none" if math.isnan(t.range_m) else f"{t.range_m:.2f} m"
    return (
        f"#{t.seq} {t.uptime_us / 1e6:8.2f} s {t.state.name} ({t.reason}) "
        f"limit {t.speed_limit_mps:.2f} m/s duty [{duty}] range {rng} "
        f"T {t.temperature_c:.1f} C authority {holder} sessions {t.sessions} "
        f"dropped {t.datagrams_dropped}"
    )


def telemetry_json(t: cp.Telemetry) -> str:
    """One datagram as JSON; f32 fields at the precision the wire carries (0.8, not
    0.800000011920929), NaN/inf as null, and the Wi-Fi block (docs/wifi.md)."""

    def num(x: float) -> float | None:
        return None if math.isnan(x) or math.isinf(x) else f32(x)

    return json.dumps(
        {
            "seq": t.seq,
            "uptime_us": t.uptime_us,
            "state": t.state.name,
            "reason": t.reason,
            "estop_active": bool(t.flags & cp.TelemetryFlag.ESTOP_ACTIVE),
            "plaintext_ctrl": bool(t.flags & cp.TelemetryFlag.PLAINTEXT_CTRL),
            "sessions": t.sessions,
            "speed_limit_mps": num(t.speed_limit_mps),
            "motor_duty": [num(d) for d in t.motor_duty],
            "wheel_radps": [num(w) for w in t.wheel_radps],
            "range_m": num(t.range_m),
            "temperature_c": num(t.temperature_c),
            "bus_voltage_v": num(t.bus_voltage_v),
            "current_a": num(t.current_a),
            "heading_deg": num(t.heading_deg),
            "last_cmd_age_ms": None
            if t.last_cmd_age_ms == cp.NO_COMMAND_AGE
            else t.last_cmd_age_ms,
            "control_ticks": t.control_ticks,
            "cmds_accepted": t.cmds_accepted,
            "cmds_clamped": t.cmds_clamped,
            "cmds_refused": t.cmds_refused,
            "datagrams_dropped": t.datagrams_dropped,
            "authority_holder": t.authority_holder or None,
            "wifi": {
                "state": t.wifi_state.name,
                "ssid": t.wifi_ssid or None,
                "rssi_dbm": t.wifi_rssi_dbm,
            },
        }
    )


@dataclass
class Tally:
    """What a listening run saw, for the summary line (also after Ctrl-C)."""

    started: float
    count: int = 0
    missing: int = 0
    last_seq: int | None = None

    def add(self, t: cp.Telemetry) -> None:
        if self.last_seq is not None:
            self.missing += max(0, ((t.seq - self.last_seq) & cp.MAX_SEQ) - 1)
        self.last_seq = t.seq
        self.count += 1

    def describe(self, now: float, why: str) -> str:
        elapsed = max(0.0, now - self.started)
        rate = self.count / elapsed if elapsed > 0 else 0.0
        return (f"{why}: {self.count} datagrams in {elapsed:.1f} s ({rate:.1f} Hz), "
                f"{self.missing} missing by seq")


@click.command("telemetry")
@target_option
@click.option("--host", help="address to listen on (default 127.0.0.1; 0.0.0.0 for a board "
              "target)")
@click.option(
    "--port",
    type=click.IntRange(0, 65535),
    help=f"telemetry port (default: the target's telemetry_port, else {TELEMETRY_PORT})",
)
@click.option("--count", type=click.IntRange(1), help="stop after this many datagrams")
@click.option(
    "--duration", "duration_s", type=click.FloatRange(0.1), help="stop after this many seconds"
)
@click.option(
    "--rate",
    "rate_only",
    is_flag=True,
    help="measure and print the rate over --duration (default 2 s) instead",
)
@click.option(
    "--timeout",
    "timeout_s",
    type=click.FloatRange(0.1),
    default=3.0,
    show_default=True,
    help="give up when nothing arrives for this long",
)
@click.option("--json", "as_json", is_flag=True, help="one JSON object per datagram")
def telemetry(
    target_spec: str | None,
    host: str | None,
    port: int | None,
    count: int | None,
    duration_s: float | None,
    rate_only: bool,
    timeout_s: float,
    as_json: bool,
) -> None:
    """Print the robot's UDP telemetry as it arrives, until --count datagrams or --duration
    seconds (or Ctrl-C); a summary line goes to stderr at the end."""
    if target_spec is not None:
        info = resolve_target(target_spec)
        if port is None:
            port = info.telemetry_port
        if host is None:
            host = "127.0.0.1" if is_emulator(info) else "0.0.0.0"
    host = host or "127.0.0.1"
    port = TELEMETRY_PORT if port is None else port
    with TelemetryListener(host, port) as listener:
        if rate_only:
            try:
                rate = listener.measure_rate(duration_s or 2.0)
            except KeyboardInterrupt:
                click.echo("interrupted before the measurement window ended", err=True)
                return
            if rate.count == 0:
                raise NoTelemetry(f"no telemetry arrived on {host}:{listener.port}")
            click.echo(rate.describe())
            return
        tally = Tally(time.perf_counter())
        try:
            why = _listen(listener, tally, host, count, duration_s, timeout_s, as_json)
        except KeyboardInterrupt:
            why = "interrupted"
        click.echo(tally.describe(time.perf_counter(), why), err=True)


def _listen(listener: TelemetryListener, tally: Tally, host: str, count: int | None,
            duration_s: float | None, timeout_s: float, as_json: bool) -> str:
    """Print datagrams until a stop condition; returns which one ended the run."""
    end = None if duration_s is None else tally.started + duration_s
    while count is None or tally.count < count:
        wait = timeout_s if end is None else min(timeout_s, end - time.perf_counter())
        if wait <= 0:
            return f"{duration_s:g} s elapsed"
        message = listener.receive(wait)
        if message is None:
            if end is not None and time.perf_counter() >= end and tally.count:
                return f"{duration_s:g} s elapsed"
            raise NoTelemetry(
                f"no telemetry on {host}:{listener.port} for {wait:.1f} s; is the robot "
                f"sending to this port?"
            )
        tally.add(message)
        click.echo(telemetry_json(message) if as_json else describe_telemetry(message))
    return f"{count} datagrams received"
