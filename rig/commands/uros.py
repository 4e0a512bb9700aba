"""`rig uros`: ros2-CLI-style shell over the rig's micro-ROS agent on the board's UART.

A thin shell over rig.uros.agent.SerialAgent (topics, echo, pub, call, stats); it knows
nothing of the XRCE wire format or the firmware.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from typing import Any

import click
import yaml

from rig.errors import UsageError
from rig.uros.agent import DEFAULT_BAUD, DEFAULT_WAIT_S, SerialAgent, json_safe

_port = click.option(
    "--port",
    "-p",
    required=True,
    help="The board's micro-ROS UART: /dev/ttyUSB0, or the emulator's \"uart\" pty.",
)
_baud = click.option("--baud", type=int, default=DEFAULT_BAUD, show_default=True)
_wait = click.option(
    "--wait",
    type=float,
    default=DEFAULT_WAIT_S,
    show_default=True,
    help="Seconds to wait for the client to log in and create its entities.",
)


def parse_args(text: str) -> dict[str, Any]:
    """A message or request given as YAML or JSON (JSON is YAML): ``{linear: {x: 0.2}}``."""
    try:
        value = yaml.safe_load(text) if text.strip() else {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at column {mark.column + 1}" if mark is not None else ""
        raise UsageError(
            f"cannot parse {text!r} as YAML/JSON{where}; e.g. '{{linear: {{x: 0.2}}}}'"
        ) from None
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise UsageError(f"the message must be a mapping of field names, got {text!r}")
    return dict(value)


def _format_sample(sample: Mapping[str, Any], as_json: bool) -> str:
    if as_json:
        return json.dumps(json_safe(sample), allow_nan=False)
    return (
        yaml.safe_dump(dict(sample), sort_keys=False, default_flow_style=False).rstrip() + "\n---"
    )


@click.group()
def uros() -> None:
    """Talk to the board's micro-ROS node over its UART (the rig plays the XRCE agent)."""


@uros.command()
@_port
@_baud
@_wait
@click.option("--json", "as_json", is_flag=True, help="One JSON object with topics and services.")
def topics(port: str, baud: int, wait: float, as_json: bool) -> None:
    """List the topics (and services) the board's node created."""
    with SerialAgent(port, baud) as agent:
        agent.wait_for_graph(wait)
        entries = agent.topics()
        services = agent.services()
    if as_json:
        click.echo(
            json.dumps(
                {
                    "topics": [e.to_json() for e in entries],
                    "services": [s.to_json() for s in services],
                }
            )
        )
        return
    for e in entries:
        click.echo(f"{e.name} [{e.type}] publishers: {e.publishers} subscribers: {e.subscribers}")
    for s in services:
        click.echo(f"{s.name} (service) [{s.request_type} -> {s.response_type}]")


@uros.command()
@click.argument("topic")
@_port
@_baud
@_wait
@click.option("--count", "-n", type=click.IntRange(min=1), help="Stop after N samples.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object per line per sample.")
@click.option("--timeout", type=float, help="Fail if the samples have not come in this long.")
def echo(
    topic: str,
    port: str,
    baud: int,
    wait: float,
    count: int | None,
    as_json: bool,
    timeout: float | None,
) -> None:
    """Print the samples the board publishes on TOPIC (e.g. /ultrasonic/front)."""
    if timeout is None and count is not None:
        timeout = wait + 2.0 + count * 1.0  # the slowest topic here runs at 1 Hz
    with SerialAgent(port, baud) as agent:
        agent.wait_for_graph(wait)
        for sample in agent.echo(topic, count, timeout):
            click.echo(_format_sample(sample, as_json))


@uros.command()
@click.argument("topic")
@click.argument("message", default="{}")
@_port
@_baud
@_wait
@click.option("--rate", "-r", type=float, help="Publish repeatedly at HZ (default: once).")
@click.option("--count", "-n", type=click.IntRange(min=1), help="Stop after N samples.")
def pub(
    topic: str,
    message: str,
    port: str,
    baud: int,
    wait: float,
    rate: float | None,
    count: int | None,
) -> None:
    """Publish MESSAGE (YAML or JSON) on TOPIC, e.g. /cmd_vel '{linear: {x: 0.2}}'."""
    value = parse_args(message)
    if rate is not None and not 0 < rate <= 1000:
        raise UsageError(f"--rate must be between 0 and 1000 Hz, got {rate:g}")
    total = count if count is not None else (1 if rate is None else None)
    period = 1.0 / rate if rate else 0.0
    with SerialAgent(port, baud) as agent:
        agent.wait_for_graph(wait)
        sent = 0
        next_at = time.monotonic()
        while total is None or sent < total:
            readers = agent.publish(topic, value)
            sent += 1
            click.echo(f"publishing #{sent} to {readers} reader(s): {json.dumps(json_safe(value))}")
            if total is not None and sent >= total:
                break
            next_at += period
            agent.run_for(max(0.0, next_at - time.monotonic()))
        # let the last sample's acknowledgement come back before the port closes
        agent.run_for(0.05)


@uros.command()
@click.argument("service")
@click.argument("args", default="{}")
@_port
@_baud
@_wait
@click.option("--timeout", type=float, default=3.0, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print the response as JSON.")
def call(
    service: str, args: str, port: str, baud: int, wait: float, timeout: float, as_json: bool
) -> None:
    """Call SERVICE with ARGS (YAML or JSON), e.g. /safety/set_speed_limit '{limit_mps: 0.8}'."""
    request = parse_args(args)
    with SerialAgent(port, baud) as agent:
        agent.wait_for_graph(wait)
        response = agent.call(service, request, timeout)
    if as_json:
        click.echo(json.dumps(json_safe(response)))
    else:
        click.echo(yaml.safe_dump(response, sort_keys=False).rstrip())


@uros.command()
@_port
@_baud
@_wait
@click.option("--duration", type=float, default=3.0, show_default=True, help="Seconds to listen.")
@click.option("--json", "as_json", is_flag=True)
def stats(port: str, baud: int, wait: float, duration: float, as_json: bool) -> None:
    """Serve the link for DURATION seconds and report frames, bytes, CRC errors,
    retransmissions and link utilisation."""
    with SerialAgent(port, baud) as agent:
        agent.wait_for_graph(wait)
        agent.run_for(duration)
        figures = agent.link_stats()
    if as_json:
        click.echo(json.dumps(figures))
        return
    for key, value in figures.items():
        if key.startswith("utilisation"):
            click.echo(f"{key}: {value * 100:.1f} %")
        elif isinstance(value, dict):
            click.echo(f"{key}:")
            for name, n in value.items():
                click.echo(f"  {name}: {n}")
        else:
            click.echo(f"{key}: {value}")
