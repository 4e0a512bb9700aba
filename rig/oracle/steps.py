"""What a scenario step is, without the firmware: the names the recorder of shadow runs
(rig.oracle.recording, used by the pytest plugin) shares with the reference model."""

from __future__ import annotations

from typing import Any

Step = dict[str, Any]

# the operators a scenario hands authority between (PSK identities on the wire)
OPERATORS = ("A", "B")
# steps that send a control request and so get a reply
REQUEST_OPS = frozenset({"cmd", "limit", "reset", "confirm", "soft_stop", "release_auth"})
# the longest single wait a step may ask for (a scenario stays bounded in board time)
MAX_WAIT_MS = 60_000.0
