"""The one ``--target`` option of every command that talks to a board.

``emu-attach:READY_FILE`` (a running emulator by its saved JSON ready line) or
``board:uart=/dev/ttyUSB0,host=IP[,rom=PORT]...`` (a real board, parsed by
:func:`rig.target.parse_board_spec`) or ``labgrid:PLACE`` (a board in a labgrid lab, held
until the command exits, docs/labgrid.md). Commands read ports from the resolved
:class:`~rig.target.ReadyInfo`, so nobody copies a port out of the ready line by hand.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from rig.errors import UsageError
from rig.target import AttachedEmulator, ReadyInfo, parse_board_spec

F = TypeVar("F", bound=Callable[..., Any])

TARGET_METAVAR = "emu-attach:FILE|board:uart=..,host=..|labgrid:PLACE"
TARGET_HELP = (
    "The board to talk to: emu-attach:FILE (FILE holds `rig emulate`'s ready line), "
    "board:uart=/dev/ttyUSB0,host=IP[,rom=PORT] (docs/bench-wiring.md) or labgrid:PLACE "
    "(acquired until the command ends, never taken from someone else; PLACE may be a "
    "pattern 'bench-*' or tag=KEY=VALUE naming one place; docs/labgrid.md)."
)


def target_option(fn: F) -> F:
    """``--target`` (stored as ``target_spec``) with the shared metavar and help, and the
    labgrid options a ``labgrid:PLACE`` target reads (--coordinator, --lg-env, --place-wait)."""
    from provisioning.labgrid import lab_options

    fn = lab_options(fn)
    return click.option("--target", "target_spec", metavar=TARGET_METAVAR, help=TARGET_HELP)(fn)


def resolve_target(spec: str) -> ReadyInfo:
    """A target string -> the board's addresses; a bad string raises a one-line UsageError."""
    kind, sep, rest = spec.partition(":")
    if kind == "emu-attach" and sep and rest:
        return AttachedEmulator.from_file(rest).info
    if kind == "board" and sep and rest:
        return parse_board_spec(rest)
    if kind == "labgrid" and sep and rest:
        # held until this command ends (--coordinator / $LG_COORDINATOR / $LG_ENV)
        from rig.lab.client import resolve_place

        return resolve_place(rest)
    raise UsageError(f"--target {spec!r}: use emu-attach:READY_FILE, board:uart=...,host=... "
                     "or labgrid:PLACE")


def default_credentials(info: ReadyInfo) -> Path | None:
    """The credentials provision-keys saved for this board by default (named by its MAC), so
    ``--credentials`` can be left out after ``provision-keys --target ...``."""
    from provisioning.errors import ValidationError
    from provisioning.identity import MacAddress, robot_identity
    from provisioning.paths import saved_credentials

    if not info.mac:
        return None
    try:
        return saved_credentials(robot_identity(MacAddress.parse(info.mac)))
    except ValidationError:
        return None


def is_emulator(info: ReadyInfo) -> bool:
    """An emulator's ready line names its bench API; a real board's target has none."""
    return info.control is not None
