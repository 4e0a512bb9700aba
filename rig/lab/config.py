"""Exporter configuration for a bench: the YAML a bench host gives ``labgrid-exporter``.

One resource group per board, named like the place that will match it. The board's serial
ports become labgrid serial resources (a local device as ``RawSerialPort``, which the exporter
serves through ser2net as RFC 2217; a port already on the network, such as the emulator's ROM
loader socket, as ``NetworkSerialPort``); its network side and the bench host's API become
the rig's own ``RigBoardNetwork`` (rig/lab/resources.py), which the exporter passes through.
"""

from __future__ import annotations

from typing import Any

import yaml

from rig.lab.resources import RESOURCE_CLASS
from rig.target import ReadyInfo, TargetError

# the micro-ROS UART's rate (docs/emulator.md) and the ROM loader's
UART_BAUD = 921600
ROM_BAUD = 115200


def serial_resource(url: str, speed: int) -> dict[str, Any]:
    """A serial port (a device path, or ``socket://HOST:PORT`` / ``rfc2217://HOST:PORT``)
    as a labgrid exporter resource entry."""
    if url.startswith("/dev/"):
        return {"cls": "RawSerialPort", "port": url, "speed": speed}
    for scheme, protocol in (("socket://", "raw"), ("rfc2217://", "rfc2217")):
        if url.startswith(scheme):
            host, _, port = url.removeprefix(scheme).partition("?")[0].rpartition(":")
            if not host or not port.isdigit():
                raise TargetError(f"serial port {url!r} is not {scheme}HOST:PORT")
            return {"cls": "NetworkSerialPort", "host": host, "port": int(port),
                    "speed": speed, "protocol": protocol}
    raise TargetError(f"serial port {url!r}: give a /dev/ path, socket:// or rfc2217:// URL")


def exporter_group(info: ReadyInfo) -> dict[str, Any]:
    """The resources of one board (a board target's or an as-board emulator's ReadyInfo)."""
    group: dict[str, Any] = {"uart": serial_resource(info.uart, int(info.extra.get(
        "uart_baud", UART_BAUD)))}
    if info.rom:
        group["rom"] = serial_resource(info.rom, ROM_BAUD)
    group["network"] = {
        "cls": RESOURCE_CLASS, "host": info.host, "dtls_port": info.dtls_port,
        "command_port": info.command_port, "telemetry_port": info.telemetry_port,
        "bench": str(info.extra.get("bench") or info.extra.get("bench_host") or ""),
        "mac": info.mac, "hooks": bool(info.extra.get("hooks", False)),
    }
    return group


def exporter_config(groups: dict[str, ReadyInfo]) -> str:
    """The exporter YAML for ``{group name: board}``."""
    body = {name: exporter_group(info) for name, info in groups.items()}
    # the exporter reads its file as a Jinja2 template: '#' starts a statement, '##' a comment
    header = ("## labgrid-exporter configuration written by `rig lab exporter-config`\n"
              "## (docs/labgrid.md); a place matches a group with EXPORTER/GROUP/*\n")
    return header + yaml.safe_dump(body, sort_keys=False)
