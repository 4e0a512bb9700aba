"""``provision-keys --target``: the board's ROM port, DTLS port, host and MAC from the same
target string the ``rig`` commands take, so nobody copies a port out of a ready line.

``emu-attach:FILE`` (FILE holds ``rig emulate``'s JSON ready line),
``board:uart=/dev/ttyUSB0,host=IP,rom=PORT[,dtls_port=N][,mac=MAC]...`` or ``labgrid:PLACE``
(held until the command ends: its ``rom`` serial port and ``RigBoardNetwork``). provisioning
stands alone (it must not import ``rig``), so this reads only the keys it needs; the rig's
parser (rig.target) is checked against it by tests/test_prov_target.py.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from provisioning.errors import ValidationError

if TYPE_CHECKING:
    from provisioning.labgrid import LabClient

BOARD_KEYS = frozenset(
    {"uart", "host", "rom", "faults", "mac", "dtls_port", "command_port", "telemetry_port",
     # the bench host and the test-hook build flag: the rig's, read past here
     "bench", "hooks"}
)
DEFAULT_DTLS_PORT = 5684


@dataclass(frozen=True)
class ProvisionTarget:
    """What provisioning needs to know of a board."""

    rom: str | None  # the ROM loader port (serial device or socket:// URL)
    host: str
    dtls_port: int
    mac: str | None
    emulator: bool


def parse_target(spec: str) -> ProvisionTarget:
    kind, sep, rest = spec.partition(":")
    if kind == "emu-attach" and sep and rest:
        return _from_ready_file(Path(rest))
    if kind == "board" and sep and rest:
        return _from_board(rest)
    if kind == "labgrid" and sep and rest:
        return _from_place(rest)
    raise ValidationError(
        f"--target {spec!r}: use emu-attach:READY_FILE, board:uart=...,host=...,rom=PORT or "
        "labgrid:PLACE"
    )


def _from_place(spec: str) -> ProvisionTarget:
    """A labgrid place, acquired until the command ends (provisioning.labgrid)."""
    from provisioning.labgrid import env_entries, hold_for_command

    client, held = hold_for_command([spec], one=True)
    place = held.locks[0].place
    return place_target(place, env_entries(client, place))


def place_target(place: str, resources: dict[str, tuple[str, dict[str, Any]]]) -> ProvisionTarget:
    """A place's resources (name -> (labgrid class, attributes)) -> what provisioning needs:
    the ``rom`` NetworkSerialPort as a pyserial URL, the board's host, DTLS port and MAC from
    the rig's ``RigBoardNetwork`` (docs/labgrid.md)."""
    from provisioning.labgrid import LabError, network_serial_url

    networks = [args for cls, args in resources.values() if cls == "RigBoardNetwork"]
    if len(networks) != 1:
        raise LabError(f"place {place} needs one RigBoardNetwork resource; it has "
                       f"{sorted(resources)} (docs/labgrid.md)")
    net = networks[0]
    rom = None
    if "rom" in resources:
        cls, args = resources["rom"]
        if cls != "NetworkSerialPort":
            raise LabError(f"place {place}: its rom port is a {cls}, not a NetworkSerialPort")
        try:
            rom = network_serial_url("rom", str(args["host"]), int(args["port"]),
                                     str(args.get("protocol", "rfc2217")))
        except (KeyError, TypeError, ValueError) as exc:
            raise LabError(f"place {place}: its rom port lacks a host or port ({exc})") from None
    try:
        return ProvisionTarget(rom=rom, host=str(net["host"]),
                               dtls_port=int(net.get("dtls_port", DEFAULT_DTLS_PORT)),
                               mac=str(net["mac"]) if net.get("mac") else None, emulator=False)
    except (KeyError, TypeError, ValueError) as exc:
        raise LabError(f"place {place}: RigBoardNetwork lacks a host or port ({exc})") from None


def lab_ports(ports: Sequence[str], client: LabClient | None = None) -> list[str]:
    """``provision-keys batch --port``: each ``labgrid:PLACE`` (or pattern, tag match) held
    until the command ends and replaced by its place's ROM port URL; other ports as given."""
    specs = [p.removeprefix("labgrid:") for p in ports if p.startswith("labgrid:")]
    if not specs:
        return list(ports)
    from provisioning.labgrid import LabError, env_entries, hold_for_command

    client, held = hold_for_command(specs, client=client)
    roms: list[str] = []
    for lock in held.locks:
        rom = place_target(lock.place, env_entries(client, lock.place)).rom
        if rom is None:
            raise LabError(f"place {lock.place} exports no rom port (docs/labgrid.md)")
        roms.append(rom)
    # the places in the order given, where the first labgrid --port stood
    first = next(i for i, p in enumerate(ports) if p.startswith("labgrid:"))
    rest = [p for p in ports if not p.startswith("labgrid:")]
    return rest[:first] + roms + rest[first:]


def _from_ready_file(path: Path) -> ProvisionTarget:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValidationError(f"cannot read the ready line from {path}: {exc.strerror}") from None
    lines = [line for line in text.splitlines() if line.strip().startswith("{")]
    if not lines:
        raise ValidationError(f"{path} holds no emulator ready line (a JSON object)")
    try:
        data = json.loads(lines[-1])
        rom = data["rom"]
        return ProvisionTarget(
            rom=None if rom is None else str(rom),
            host=str(data.get("host", "127.0.0.1")),
            dtls_port=int(data["dtls_port"]),
            mac=None if data.get("mac") is None else str(data["mac"]),
            emulator=data.get("control") is not None,
        )
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ValidationError(f"{path}: not an emulator ready line ({exc})") from None


def _from_board(spec: str) -> ProvisionTarget:
    fields: dict[str, str] = {}
    for part in spec.split(","):
        key, sep, value = part.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ValidationError(f"board target part {part!r} is not KEY=VALUE")
        fields[key.strip()] = value.strip()
    unknown = set(fields) - BOARD_KEYS
    if unknown:
        raise ValidationError(
            f"board target has unknown keys {sorted(unknown)}; known: {sorted(BOARD_KEYS)}"
        )
    for required in ("uart", "host"):  # as the rig's parser: one string serves both tools
        if required not in fields:
            raise ValidationError(f"board target needs {required}=...: got {spec!r}")
    try:
        dtls_port = int(fields.get("dtls_port", DEFAULT_DTLS_PORT))
    except ValueError:
        raise ValidationError(f"board target dtls_port is not a number: {spec!r}") from None
    return ProvisionTarget(rom=fields.get("rom"), host=fields["host"], dtls_port=dtls_port,
                           mac=fields.get("mac"), emulator=False)
