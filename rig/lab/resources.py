"""The rig's own labgrid resource: the parts of a bench labgrid has no class for.

labgrid exports a board's serial ports itself (``RawSerialPort`` on the bench host becomes a
``NetworkSerialPort`` served by ser2net as RFC 2217). The board's network address (DTLS,
plaintext commands, telemetry) and the bench host's API have no labgrid class: the exporter
passes an unknown resource class through as it is, and a client learns the class by
importing this module (an environment file's ``imports: [rig.lab.resources]``), which
registers it with labgrid's target factory.
"""

from __future__ import annotations

from typing import Any

import attr
from labgrid.factory import target_factory
from labgrid.resource.common import Resource

RESOURCE_CLASS = "RigBoardNetwork"


def _int(value: Any) -> int:
    return int(value)


@target_factory.reg_resource
@attr.s(eq=False)
class RigBoardNetwork(Resource):  # type: ignore[misc]  # labgrid ships no type hints
    """A board's network side and its bench host, as the exporter publishes them.

    Args:
        host: the board's IP address (DTLS, plaintext commands)
        dtls_port: DTLS control port
        command_port: plaintext command port
        telemetry_port: UDP port the board sends telemetry to
        bench: the bench host's API, ``HOST:PORT`` (``rig bench-host``), or ""
        mac: the board's eFuse MAC, or ""
        hooks: the firmware was built with CONFIG_ROBOT_TEST_HOOKS=y
    """

    host: str = attr.ib(validator=attr.validators.instance_of(str))
    dtls_port: int = attr.ib(default=5684, converter=_int)
    command_port: int = attr.ib(default=8888, converter=_int)
    telemetry_port: int = attr.ib(default=9999, converter=_int)
    bench: str = attr.ib(default="", validator=attr.validators.instance_of(str))
    mac: str = attr.ib(default="", validator=attr.validators.instance_of(str))
    hooks: bool = attr.ib(default=False, converter=bool)
