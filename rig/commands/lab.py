"""``rig lab``: the rig on labgrid (docs/labgrid.md): a demo lab on one machine, and the
exporter configuration of a local bench."""

from __future__ import annotations

from pathlib import Path

import click

from rig.errors import UsageError


@click.group("lab")
def lab() -> None:
    """Bench fleets on labgrid: places, locks and parallel suites (docs/labgrid.md)."""


@lab.command("demo")
@click.option("--boards", type=click.IntRange(1, 8), default=2, show_default=True,
              help="How many emulated boards (one exporter and one place each).")
@click.option("--state-dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Where the coordinator, boards, exporters and their logs live (0700).")
def demo(boards: int, state_dir: Path) -> None:
    """A labgrid lab on this machine: a coordinator, BOARDS emulators posing as boards with
    their bench hosts, one labgrid exporter each (UART and ROM port through ser2net as
    RFC 2217) and a place per board. Prints one JSON ready line {"coordinator":
    "127.0.0.1:PORT", "places": [...]}, runs until SIGINT/SIGTERM, then stops everything and
    exits 0."""
    from rig.lab.demo import run_demo

    status = run_demo(state_dir, boards)
    if status:
        raise SystemExit(status)


@lab.command("exporter-config")
@click.option("--target", "target_spec", required=True,
              metavar="board:uart=..,host=..|emu-attach:FILE",
              help="The local bench (as for rig bench --target; an `rig emulate --as-board` "
              "ready line works through emu-attach:FILE).")
@click.option("--place", default="board-1", show_default=True,
              help="The resource group's name (a place matches it as EXPORTER/PLACE/*).")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the YAML here (default: stdout).")
def exporter_config_cmd(target_spec: str, place: str, output: Path | None) -> None:
    """Write the labgrid-exporter YAML that exports this bench's board: its serial ports and
    the rig's RigBoardNetwork (network address, bench host API)."""
    from rig.lab.config import exporter_config
    from rig.target import AttachedEmulator, parse_board_spec

    kind, sep, rest = target_spec.partition(":")
    if kind == "board" and sep and rest:
        info = parse_board_spec(rest)
    elif kind == "emu-attach" and sep and rest:
        attached = AttachedEmulator.from_file(rest).info
        spec = attached.extra.get("board_target")
        if not isinstance(spec, str):
            raise UsageError(f"the ready line in {rest} is not an `rig emulate --as-board` one "
                             "(no board_target)")
        info = parse_board_spec(spec.removeprefix("board:"))
    else:
        raise UsageError(f"--target {target_spec!r}: use board:uart=...,host=... or "
                         "emu-attach:FILE")
    if not place or "/" in place:
        raise UsageError(f"--place {place!r}: a name without '/'")
    text = exporter_config({place: info})
    if output is None:
        click.echo(text, nl=False)
    else:
        output.write_text(text)
        click.echo(f"wrote {output}; run: labgrid-exporter -c COORDINATOR {output}", err=True)
