"""The console's dialogs (help, speed limit, faults, provisioning); see
:mod:`rig.console.screens.dialogs`. They post backend actions and never touch a socket.
"""

from rig.console.screens.dialogs import (
    FAULTS,
    FaultScreen,
    HelpScreen,
    ProvisionScreen,
    SpeedLimitScreen,
)

__all__ = ["FAULTS", "FaultScreen", "HelpScreen", "ProvisionScreen", "SpeedLimitScreen"]
