"""``rig console``: the Textual bench console on an emulator (started or attached) or a board.

Turns options into a target factory and a backend, then runs the app; it knows nothing of
panels or widgets.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import click

from provisioning.labgrid import lab_options
from rig.commands._target import default_credentials, resolve_target
from rig.errors import UsageError
from rig.target import AttachedEmulator, BoardTarget, SpawnedEmulator, Target, parse_board_spec


def target_factory(spec: str | None) -> tuple[Callable[[], Target], str]:
    """A callable that opens the target (run on the backend thread) and a name for the screen."""
    if spec is None or spec == "auto":
        from rig.target import resolve_auto

        choice = resolve_auto()
        print(choice.reason, file=sys.stderr)  # before the screen opens: why this target
        spec = choice.spec
    if spec == "emu":
        # the emulator's stderr would draw over the screen
        return (lambda: SpawnedEmulator.start(clock="real", stderr=subprocess.DEVNULL)), "emu"
    kind, sep, rest = spec.partition(":")
    if kind == "emu-attach" and sep and rest:
        AttachedEmulator.from_file(rest)  # refuse a bad file before the screen opens
        return (lambda: AttachedEmulator.from_file(rest)), f"emu-attach:{rest}"
    if kind == "board" and sep and rest:
        info = parse_board_spec(rest)
        return (lambda: BoardTarget(info)), f"board:{info.uart}"
    raise UsageError(
        f"--target {spec!r}: use emu, emu-attach:READY_FILE or board:uart=...,host=..."
    )


@click.command("console")
@click.option("--target", "target_spec",
              metavar="auto|emu|emu-attach:FILE|board:uart=..,host=..|labgrid:PLACE",
              help="What to drive (default auto: rig-bench.toml / $RIG_BENCH, else an ESP32-S3 "
                   "on USB, else a loopback emulator in real time; labgrid:PLACE is held until "
                   "the console closes, docs/labgrid.md).")
@lab_options
@click.option("--credentials", type=click.Path(dir_okay=False, path_type=Path),
              help="provision-keys credentials file (DTLS control; default: the one "
                   "provision-keys saved for the --target's MAC); else provision from the "
                   "console (k).")
@click.option("--log-dir", type=click.Path(file_okay=False, path_type=Path), default=".",
              show_default=True, help="Where ctrl+s saves the event log.")
@click.option("--rosbridge", "rosbridge_url", metavar="ws://HOST:PORT",
              help="A companion's rosbridge, whose clients the links panel lists (default: "
                   "the emulator's ready line says, when it runs one).")
@click.option("--shadow", is_flag=True,
              help="Follow the target with the reference firmware and show the moment they "
                   "diverge (an emulator: it needs the safety event log; docs/oracle.md).")
def console(target_spec: str | None, credentials: Path | None, log_dir: Path,
            rosbridge_url: str | None, shadow: bool) -> None:
    """Live bench console: safety state, links, motors, sensors; drive and inject faults."""
    from rig.console.app import ConsoleApp
    from rig.console.backend import LiveBackend
    from rig.links.dtls_client import load_credentials

    if target_spec is not None and target_spec.startswith("labgrid:"):
        # acquired once, held until the command ends; the console drives it as a board
        from rig.lab.client import board_spec, resolve_place

        target_spec = board_spec(resolve_place(target_spec.removeprefix("labgrid:")))
    if credentials is None and target_spec not in (None, "emu"):
        assert target_spec is not None
        credentials = default_credentials(resolve_target(target_spec))
    creds = load_credentials(credentials) if credentials is not None else None
    factory, name = target_factory(target_spec)
    if rosbridge_url is not None and not rosbridge_url.startswith(("ws://", "wss://")):
        raise click.BadParameter(f"{rosbridge_url!r} is not a ws:// URL", param_hint="--rosbridge")
    backend = LiveBackend(factory, name, creds, credentials, rosbridge_url=rosbridge_url,
                          shadow=shadow)
    app = ConsoleApp(backend, log_dir=log_dir)
    app.run()
    if backend.error:
        print(f"error: {backend.error}", file=sys.stderr)
        sys.exit(1)
