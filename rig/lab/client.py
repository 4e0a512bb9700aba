"""Targets from labgrid places: a held place's resources turned into the rig's board target.

The locks themselves (acquire through the coordinator, release on every way out, patterns
and tag matches) are :mod:`provisioning.labgrid`'s, shared with provision-keys. The
resources come from ``labgrid-client env`` and are built with labgrid's target factory, so
every class (the rig's ``RigBoardNetwork`` included, registered by importing
:mod:`rig.lab.resources`, or by an environment file's ``imports:``) is checked the labgrid way.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

# the place locks are provisioning's (provision-keys takes labgrid:PLACE too, and must not
# import rig); re-exported here for the rig's commands and tests
from provisioning.labgrid import (
    CLIENT_TIMEOUT_S,
    DEFAULT_COORDINATOR,
    RFC2217_OPTIONS,
    HeldPlaces,
    LabClient,
    LabError,
    PlaceBusy,
    PlaceLock,
    coordinator_address,
    expand_places,
    hold_for_command,
    holding,
    is_pattern,
    labgrid_tool,
    last_line,
    load_environment,
    serial_url,
)
from rig.target import ReadyInfo, format_board_spec, parse_board_spec

__all__ = [
    "CLIENT_TIMEOUT_S", "DEFAULT_COORDINATOR", "RFC2217_OPTIONS", "HeldPlaces", "LabClient",
    "LabError", "PlaceBusy", "PlaceLock", "board_info", "board_spec", "coordinator_address",
    "credential_for", "expand_places", "held_place", "hold_for_command", "holding", "infos",
    "is_pattern", "labgrid_tool", "last_line", "load_environment", "resolve_place",
    "serial_url",
]

def board_info(place: str, resources: list[dict[str, Any]]) -> ReadyInfo:
    """A place's resources (labgrid env entries) -> the rig's board ReadyInfo, each built
    and checked by labgrid's target factory."""
    from labgrid.factory import target_factory
    from labgrid.target import Target as LabgridTarget

    from rig.lab.resources import RigBoardNetwork  # importing it registers it with labgrid

    target = LabgridTarget(place)
    built: dict[str, Any] = {}
    for entry in resources:
        ((cls, args),) = entry.items()
        args = dict(args or {})
        name = str(args.pop("name", cls))
        try:
            built[name] = target_factory.make_resource(target, cls, name, args)
        except Exception as exc:  # unknown class, bad attribute (labgrid's errors)
            raise LabError(f"place {place}: resource {name} ({cls}): {exc}") from None
    networks = [r for r in built.values() if isinstance(r, RigBoardNetwork)]
    if len(networks) != 1 or "uart" not in built:
        raise LabError(f"place {place} needs one RigBoardNetwork and a serial port named "
                       f"'uart'; it has {sorted(built)} (docs/labgrid.md)")
    net = networks[0]
    fields: dict[str, object] = {
        "uart": serial_url(built["uart"]),
        "rom": serial_url(built["rom"]) if "rom" in built else None,
        "host": net.host, "dtls_port": net.dtls_port, "command_port": net.command_port,
        "telemetry_port": net.telemetry_port, "bench": net.bench or None,
        "mac": net.mac or None, "hooks": bool(net.hooks),
    }
    info = parse_board_spec(format_board_spec(fields).removeprefix("board:"))
    return ReadyInfo(info.mac, info.uart, info.rom, info.dtls_port, info.command_port,
                     info.telemetry_port, info.control, info.host,
                     {**info.extra, "labgrid_place": place})


def infos(client: LabClient, held: HeldPlaces) -> dict[str, ReadyInfo]:
    """Every held place resolved into the rig's board target."""
    return {lock.place: board_info(lock.place, client.target_config(lock.place))
            for lock in held.locks}


@contextlib.contextmanager
def held_place(place: str, coordinator: str | None = None, lg_env: str | None = None,
               wait_s: float = 0.0) -> Iterator[ReadyInfo]:
    """One place acquired and resolved for the length of the ``with``."""
    from provisioning.labgrid import LabOptions

    with holding([place], LabOptions(coordinator, lg_env, wait_s)) as (client, held):
        yield infos(client, held)[place]


def resolve_place(spec: str) -> ReadyInfo:
    """``labgrid:SPEC`` of a command that takes one board: SPEC is a place, a pattern or a
    tag match that names exactly one place; held until the command ends
    (:func:`provisioning.labgrid.hold_for_command`)."""
    client, held = hold_for_command([spec], one=True)
    return infos(client, held)[held.locks[0].place]


def credential_for(place: str, info: ReadyInfo, files: tuple[Path, ...],
                   in_order: int | None = None) -> Path:
    """Of several credentials files, the one for this board: the file holding the robot
    identity of the place's MAC; without a MAC, the one at ``in_order`` (--target order)."""
    from provisioning.identity import MacAddress, robot_identity
    from rig.links.dtls_client import load_credentials

    if info.mac:
        wanted = robot_identity(MacAddress.parse(info.mac))
        for path in files:
            if any(c.identity == wanted for c in load_credentials(path).identities):
                return path
        raise LabError(f"place {place}: none of the --credentials files holds {wanted} "
                       f"(board {info.mac})")
    if in_order is None:
        raise LabError(f"place {place} names no MAC, so its --credentials file cannot be "
                       "chosen: give one --credentials per --target, in order")
    return files[in_order]


def board_spec(info: ReadyInfo) -> str:
    """The ``board:...`` string of a resolved place (what ``rig bench`` hands pytest)."""
    return format_board_spec({
        "uart": info.uart, "rom": info.rom, "host": info.host, "dtls_port": info.dtls_port,
        "command_port": info.command_port, "telemetry_port": info.telemetry_port,
        "bench": info.extra.get("bench"), "faults": info.extra.get("faults"),
        "mac": info.mac or None, "hooks": bool(info.extra.get("hooks")),
    })
