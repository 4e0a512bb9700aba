"""The ``rig`` command: a thin shell over library functions the tests and the console call too.

Subcommands live one per module under :mod:`rig.commands` and are imported only when used,
so ``rig --help`` stays fast.
"""

from __future__ import annotations

import importlib
import sys
from typing import Any

import click

from rig.errors import run_cli

# name -> "module:attribute" of a click command
COMMANDS: dict[str, str] = {
    "bench": "rig.commands.bench:bench",
    "bench-host": "rig.commands.bench_host:bench_host",
    "benchmark": "rig.commands.benchmark:benchmark",
    "sim-demo": "rig.commands.sim_demo:sim_demo",
    "rom-server": "rig.commands.rom_server:rom_server",
    "emulate": "rig.commands.emulate:emulate",
    "companion": "rig.commands.companion:companion",
    "fault": "rig.commands.fault:fault",
    "bench-io": "rig.commands.bench_io:bench_io",
    "send": "rig.commands.send:send",
    "telemetry": "rig.commands.telemetry:telemetry",
    "uros": "rig.commands.uros:uros",
    "wifi": "rig.commands.wifi:wifi",
    "console": "rig.commands.console:console",
    "lab": "rig.commands.lab:lab",
    "scenarios": "rig.commands.scenarios:scenarios",
    "image": "rig.commands.image:image",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        target = COMMANDS.get(cmd_name)
        if target is None:
            return None
        module_name, attr = target.split(":")
        command: Any = getattr(importlib.import_module(module_name), attr)
        assert isinstance(command, click.Command)
        return command


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="esp32s3-bench-rig")
def cli() -> None:
    """Bench rig for the ESP32-S3 robot: emulate, provision, drive and test it."""


def main() -> None:
    def entry() -> None:
        try:
            status = cli.main(standalone_mode=False)
        except click.exceptions.Abort:
            # Ctrl-C outside a command's own handling (while imports run, say): one line and
            # 130 from run_cli, never click's "Aborted!"
            raise KeyboardInterrupt from None
        except click.ClickException as exc:
            exc.show()
            sys.exit(exc.exit_code)
        if isinstance(status, int) and status:
            sys.exit(status)

    run_cli(entry)
