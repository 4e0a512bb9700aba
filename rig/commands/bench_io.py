"""``rig bench-io``: the emulated bench's buttons and probes from the shell (E-stop, ground
truth, power cycle, stepped time, the technician's relay service action, events).

A thin shell over the bench API client (docs/bench-api.md); knows nothing of the emulator.
"""

from __future__ import annotations

import json
from typing import Any

import click

from rig.commands._bench_target import BenchUnreachable, bench_options, connect
from rig.emulator.bench_api import BenchApiError, BenchClient


def _call(ctx: click.Context, op: str, **args: Any) -> Any:
    client: BenchClient = ctx.obj
    try:
        return client.call(op, **args)
    except BenchApiError as exc:
        raise BenchUnreachable(f"{op}: {exc}") from None


def describe_ground_truth(gt: dict[str, Any]) -> str:
    """A few human lines of the bench API's status result."""
    lines = [f"t={gt['now_us'] / 1e6:.3f} s  boots={gt['boots']}  provisioned={gt['provisioned']}"]
    safety = gt.get("safety")
    if safety is None:
        lines.append("firmware: not running (download mode)")
    else:
        lines.append(
            f"safety: {safety['state']} ({safety['reason']})  limit "
            f"{safety['speed_limit_mps']:.2f} m/s  ticks {safety['control_ticks']}  "
            f"relay faults {safety['relay_fault_count']}"
            f"{' LATCHED' if safety['relay_fault_latched'] else ''}"
        )
    motors = "  ".join(f"{m['name']} {m['drive']:+.3f} {m['mode']}" for m in gt["motors"])
    lines.append(f"motors: {motors}  power={'on' if gt['motor_power'] else 'off'}")
    relay = "  ".join(
        f"{r['channel']} coil={int(r['coil_energised'])} main={int(r['main_closed'])} "
        f"mirror={int(r['mirror_closed'])} {r['failure']}"
        for r in gt["relay"]
    )
    lines.append(f"relay: {relay}")
    lines.append(
        f"INA219 {gt['ina219_true_current_a']:.3f} A  battery {gt['battery_v']:.2f} V  "
        f"obstacle {gt['obstacle_m']}  button {'pressed' if gt['button_pressed'] else 'up'}"
    )
    return "\n".join(lines)


@click.group("bench-io")
@bench_options
@click.pass_context
def bench_io(ctx: click.Context, control: str | None, target_spec: str | None) -> None:
    """Drive the emulated bench: estop, status, power-cycle, advance, service-relay, events."""
    ctx.obj = ctx.with_resource(connect(control, target_spec))


@bench_io.command("estop")
@click.argument("action", type=click.Choice(["press", "release"]))
@click.pass_context
def estop(ctx: click.Context, action: str) -> None:
    """Press or release the E-stop button."""
    click.echo(json.dumps(_call(ctx, "estop", action=action)))


@bench_io.command("status")
@click.option("--json", "as_json", is_flag=True, help="The whole ground truth as JSON.")
@click.pass_context
def status(ctx: click.Context, as_json: bool) -> None:
    """Ground truth: motor outputs, relay contacts, safety state, sensors."""
    gt = _call(ctx, "status")
    click.echo(json.dumps(gt) if as_json else describe_ground_truth(gt))


@bench_io.command("power-cycle")
@click.pass_context
def power_cycle(ctx: click.Context) -> None:
    """Cut power and boot again from flash."""
    click.echo(json.dumps(_call(ctx, "power_cycle")))


@bench_io.command("advance")
@click.argument("ms", type=click.FloatRange(0))
@click.pass_context
def advance(ctx: click.Context, ms: float) -> None:
    """Advance a stepped clock by MS milliseconds."""
    click.echo(json.dumps(_call(ctx, "advance", ms=ms)))


@bench_io.command("service-relay")
@click.pass_context
def service_relay(ctx: click.Context) -> None:
    """The technician's service action that clears a latched RELAY_FAULT."""
    click.echo(json.dumps(_call(ctx, "service_relay")))


@bench_io.command("events")
@click.option("--since", type=int, default=0, show_default=True)
@click.pass_context
def events(ctx: click.Context, since: int) -> None:
    """Safety transitions with timestamps, one JSON object a line."""
    for event in _call(ctx, "events", since=since)["events"]:
        click.echo(json.dumps(event))


@bench_io.command("counters")
@click.pass_context
def counters(ctx: click.Context) -> None:
    """Network drop/traffic counters, UART counters, ROM sessions."""
    click.echo(json.dumps(_call(ctx, "counters"), indent=2))


@bench_io.command("hello")
@click.pass_context
def hello(ctx: click.Context) -> None:
    """Protocol version, clock kind, MAC, known operations."""
    click.echo(json.dumps(_call(ctx, "hello")))
