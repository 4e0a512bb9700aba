"""`rig uros`: ros2-CLI-style shell over the rig's micro-ROS agent on the board's UART.

A thin shell over rig.uros.agent.SerialAgent (topics, echo, pub, call, stats); it knows
nothing of the XRCE wire format or the firmware.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import click
import yaml

from firmware_ref.xrce.types import (
    SERVICE_TYPES,
    Array,
    FieldType,
    MessageType,
    Sequence,
    message_type_by_dds_name,
)
from rig.commands._target import resolve_target, target_option
from rig.commands._wire import f32
from rig.errors import UsageError
from rig.uros.agent import DEFAULT_BAUD, DEFAULT_WAIT_S, SerialAgent, ServiceEntry, json_safe

F = TypeVar("F", bound=Callable[..., Any])



def _port(fn: F) -> F:
    fn = target_option(fn)
    return click.option(
        "--port",
        "-p",
        help="The board's micro-ROS UART: /dev/ttyUSB0, or the emulator's \"uart\" pty "
        "(default: the --target's uart).",
    )(fn)


_baud = click.option("--baud", type=int, default=DEFAULT_BAUD, show_default=True)
_wait = click.option(
    "--wait",
    type=float,
    default=DEFAULT_WAIT_S,
    show_default=True,
    help="At most this many seconds for the client to log in and create its entities; the "
    "command goes on as soon as the graph has settled.",
)


def uart_of(port: str | None, target_spec: str | None) -> str:
    """The UART to serve: --port, else the target's ``uart``; exactly one of them."""
    if (port is None) == (target_spec is None):
        raise UsageError("give the UART: --port /dev/ttyUSB0 or --target emu-attach:FILE")
    if port is not None:
        return port
    assert target_spec is not None
    return resolve_target(target_spec).uart


def ros_service_type(dds_type: str) -> str:
    """``std_srvs::srv::dds_::Trigger_Request_`` -> ``std_srvs/srv/Trigger`` (ROS 2 names)."""
    for st in SERVICE_TYPES.values():
        if dds_type in (st.request.dds_type_name, st.response.dds_type_name):
            return st.ros_name
    # a type the rig has no layout for: undo the DDS mangling by rule
    name = dds_type.replace("::dds_::", "::").removesuffix("_")
    for suffix in ("_Request", "_Response"):
        name = name.removesuffix(suffix)
    return name.replace("::", "/")


def round_to_wire(value: Any, ftype: FieldType) -> Any:
    """A decoded value with float32 fields at float32 precision (0.8, not 0.800000011920929)."""
    if isinstance(ftype, MessageType):
        if not isinstance(value, Mapping):
            return value
        types = {f.name: f.type for f in ftype.fields}
        return {k: round_to_wire(v, types[k]) if k in types else v for k, v in value.items()}
    if isinstance(ftype, Array | Sequence):
        if not isinstance(value, list | tuple):
            return value
        return [round_to_wire(v, ftype.element) for v in value]
    if ftype == "float32" and isinstance(value, float):
        return f32(value)
    return value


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
def topics(port: str | None, target_spec: str | None, baud: int, wait: float,
           as_json: bool) -> None:
    """List the topics (and services) the board's node created."""
    with SerialAgent(uart_of(port, target_spec), baud) as agent:
        agent.wait_for_graph(wait)
        entries = agent.topics()
        services = agent.services()
    if as_json:
        click.echo(
            json.dumps(
                {
                    "topics": [e.to_json() for e in entries],
                    "services": [_service_json(s) for s in services],
                }
            )
        )
        return
    for e in entries:
        click.echo(f"{e.name} [{e.type}] publishers: {e.publishers} subscribers: {e.subscribers}")
    for s in services:
        click.echo(f"{s.name} (service) [{ros_service_type(s.request_type)}]")


def _service_json(s: ServiceEntry) -> dict[str, Any]:
    return {**s.to_json(), "type": ros_service_type(s.request_type)}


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
    port: str | None,
    target_spec: str | None,
    baud: int,
    wait: float,
    count: int | None,
    as_json: bool,
    timeout: float | None,
) -> None:
    """Print the samples the board publishes on TOPIC (e.g. /ultrasonic/front)."""
    if timeout is None and count is not None:
        timeout = wait + 2.0 + count * 1.0  # the slowest topic here runs at 1 Hz
    with SerialAgent(uart_of(port, target_spec), baud) as agent:
        agent.wait_for_graph(wait)
        entry = next((e for e in agent.topics() if e.name == topic), None)
        mt = None if entry is None else message_type_by_dds_name(entry.dds_type)
        for sample in agent.echo(topic, count, timeout):
            shown = sample if mt is None else round_to_wire(sample, mt)
            click.echo(_format_sample(shown, as_json))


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
    port: str | None,
    target_spec: str | None,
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
    with SerialAgent(uart_of(port, target_spec), baud) as agent:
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
    service: str, args: str, port: str | None, target_spec: str | None, baud: int, wait: float,
    timeout: float, as_json: bool,
) -> None:
    """Call SERVICE with ARGS (YAML or JSON), e.g. /safety/set_speed_limit '{limit_mps: 0.8}'."""
    request = parse_args(args)
    with SerialAgent(uart_of(port, target_spec), baud) as agent:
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
def stats(port: str | None, target_spec: str | None, baud: int, wait: float, duration: float,
          as_json: bool) -> None:
    """Serve the link for DURATION seconds and report frames, bytes, CRC errors,
    retransmissions and link utilisation."""
    with SerialAgent(uart_of(port, target_spec), baud) as agent:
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
