"""`rig telemetry`: listen on the UDP telemetry port, print decoded datagrams or their rate.

A thin shell over rig.links.telemetry.TelemetryListener; knows nothing of the firmware.
"""

from __future__ import annotations

import json
import math
import time

import click

from firmware_ref.net.udp_plain import TELEMETRY_PORT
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
    def num(x: float) -> float | None:
        return None if math.isnan(x) or math.isinf(x) else x

    return json.dumps(
        {
            "seq": t.seq,
            "uptime_us": t.uptime_us,
            "state": t.state.name,
            "reason": t.reason,
            "estop_active": bool(t.flags & cp.TelemetryFlag.ESTOP_ACTIVE),
            "plaintext_ctrl": bool(t.flags & cp.TelemetryFlag.PLAINTEXT_CTRL),
            "sessions": t.sessions,
            "speed_limit_mps": t.speed_limit_mps,
            "motor_duty": list(t.motor_duty),
            "wheel_radps": list(t.wheel_radps),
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
        }
    )


@click.command("telemetry")
@click.option("--host", default="127.0.0.1", show_default=True, help="address to listen on")
@click.option(
    "--port",
    type=click.IntRange(0, 65535),
    default=TELEMETRY_PORT,
    show_default=True,
    help="telemetry port (the emulator's telemetry_port)",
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
    host: str,
    port: int,
    count: int | None,
    duration_s: float | None,
    rate_only: bool,
    timeout_s: float,
    as_json: bool,
) -> None:
    """Print the robot's UDP telemetry as it arrives (Ctrl-C to stop)."""
    with TelemetryListener(host, port) as listener:
        if rate_only:
            rate = listener.measure_rate(duration_s or 2.0)
            if rate.count == 0:
                raise NoTelemetry(f"no telemetry arrived on {host}:{listener.port}")
            click.echo(rate.describe())
            return
        end = None if duration_s is None else time.perf_counter() + duration_s
        seen = 0
        while count is None or seen < count:
            wait = timeout_s if end is None else min(timeout_s, end - time.perf_counter())
            if wait <= 0:
                break
            message = listener.receive(wait)
            if message is None:
                if end is not None and time.perf_counter() >= end and seen:
                    break
                raise NoTelemetry(
                    f"no telemetry on {host}:{listener.port} for {wait:.1f} s; is the robot "
                    f"sending to this port?"
                )
            seen += 1
            click.echo(telemetry_json(message) if as_json else describe_telemetry(message))
