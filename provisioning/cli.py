"""The ``provision-keys`` command line (filled in by the provisioning issue)."""

from __future__ import annotations

import click

from rig.errors import run_cli


@click.group(invoke_without_command=True)
def cli() -> None:
    """Provision an ESP32-S3 robot board: DTLS PSKs, Wi-Fi, operators, speed limit."""


def main() -> None:
    run_cli(lambda: cli.main(standalone_mode=True))
