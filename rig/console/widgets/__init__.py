"""The console's panels (rich text from a View); see :mod:`rig.console.widgets.panels`.

Rendering only: nothing here knows where a view came from.
"""

from rig.console.widgets.panels import (
    LinksPanel,
    MotionPanel,
    Panel,
    SafetyPanel,
    SensorsPanel,
    signed_bar,
    sparkline,
)

__all__ = [
    "LinksPanel",
    "MotionPanel",
    "Panel",
    "SafetyPanel",
    "SensorsPanel",
    "signed_bar",
    "sparkline",
]
