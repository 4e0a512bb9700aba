"""``rig wifi``: the emulated board's Wi-Fi state and the simulated access points around it.

A thin shell over the bench API's ``wifi_*`` operations (rig.emulator.wifi_service); it knows
nothing of the station or the portal themselves (docs/wifi.md).
"""

from __future__ import annotations

import json
from typing import IO, Any

import click

from rig.commands._bench_target import BenchUnreachable, bench_options, connect
from rig.emulator.bench_api import BenchApiError


def _call(control: str | None, target_spec: str | None, op: str, **args: Any) -> Any:
    with connect(control, target_spec) as client:
        try:
            return client.call(op, **args)
        except BenchApiError as exc:
            raise BenchUnreachable(f"the emulator refused {op}: {exc}") from None


@click.group("wifi")
def wifi() -> None:
    """Wi-Fi of an emulated board: its station state and the simulated radio environment."""


@wifi.command("status")
@bench_options
def status(control: str | None, target_spec: str | None) -> None:
    """State, SSID, signal, credential source and last failure (never a password)."""
    click.echo(json.dumps(_call(control, target_spec, "wifi_status")))


@wifi.command("aps")
@bench_options
def aps(control: str | None, target_spec: str | None) -> None:
    """The simulated access points (without their passphrases), one JSON object a line."""
    for ap in _call(control, target_spec, "wifi_aps"):
        click.echo(json.dumps(ap))


@wifi.command("ap-set")
@bench_options
@click.argument("ssid")
@click.option("--passphrase-file", type=click.File("r", encoding="utf-8"),
              help="The AP's WPA2 passphrase, first line of FILE (- for stdin).")
@click.option("--rssi", "rssi_dbm", type=click.IntRange(-120, 0), default=-55, show_default=True)
@click.option("--auth", type=click.Choice(["wpa2-psk", "wpa2/wpa3-psk", "open"]),
              default="wpa2-psk", show_default=True)
@click.option("--channel", type=click.IntRange(1, 14), default=6, show_default=True)
def ap_set(
    control: str | None,
    target_spec: str | None,
    ssid: str,
    passphrase_file: IO[str] | None,
    rssi_dbm: int,
    auth: str,
    channel: int,
) -> None:
    """Add or replace the access point SSID (move it, re-key it, weaken its signal)."""
    passphrase = "" if passphrase_file is None else passphrase_file.readline().rstrip("\r\n")
    result = _call(control, target_spec, "wifi_ap_set", ssid=ssid, passphrase=passphrase,
                   rssi_dbm=rssi_dbm, auth=auth, channel=channel)  # fmt: skip
    click.echo(json.dumps(result))


@wifi.command("ap-remove")
@bench_options
@click.argument("ssid")
def ap_remove(control: str | None, target_spec: str | None, ssid: str) -> None:
    """Switch the access point SSID off (a joined board loses its link)."""
    click.echo(json.dumps(_call(control, target_spec, "wifi_ap_remove", ssid=ssid)))
