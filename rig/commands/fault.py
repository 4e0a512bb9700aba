"""``rig fault``: inject or clear a fault on an emulated bench through its bench API.

A thin shell over :class:`rig.emulator.faults.FaultInjector` (the ``fault`` / ``fault_clear``
operations of docs/bench-api.md); knows nothing of how faults are simulated.
"""

from __future__ import annotations

import json

import click

from rig.commands._bench_target import BenchUnreachable, bench_options, connect, parse_pairs
from rig.emulator.bench_api import BenchApiError
from rig.errors import UsageError


@click.command("fault", context_settings={"ignore_unknown_options": True})
@bench_options
@click.argument("words", nargs=-1, required=True)
def fault(control: str | None, target_spec: str | None, words: tuple[str, ...]) -> None:
    """Inject a fault: KIND [KEY=VALUE...], or clear one: clear KIND [KEY=VALUE...].

    \b
    Kinds and their arguments (docs/bench-api.md):
      relay     channel=K1|K2 mode=stuck_open|stuck_closed|welded
      nfault    driver=0|1 [cycles=N | ms=T]        (neither: permanent)
      current   amps=A | start_a=A end_a=B ms=T     (INA219 constant or ramp)
      brownout  volts=V [ms=T]
      stall     ms=T                                 (control loop held)
      i2c_nack  address=mcp23017|ina219|bno055|0xNN [transactions=N]
      obstacle  distance_m=D|none
      uart      [bit_error_rate=P] [drop_rate=P] [pause_ms=T]
      jam       motor=0..3
    Example: rig fault --control 127.0.0.1:4005 nfault driver=0 cycles=3
    """
    clearing = words[0] == "clear"
    rest = words[1:] if clearing else words
    if not rest:
        raise UsageError("name the fault kind, e.g. `rig fault clear relay`")
    kind, args = rest[0], parse_pairs(rest[1:])
    with connect(control, target_spec) as client:
        try:
            result = client.call("fault_clear" if clearing else "fault", kind=kind, **args)
        except BenchApiError as exc:
            raise BenchUnreachable(f"the emulator refused the fault: {exc}") from None
    click.echo(json.dumps(result))
