"""The bench around the robot: targets, links, simulated hardware, fault injection, the pytest
plugin, reports, the console and the ``rig`` CLI. It may use :mod:`firmware_ref`, never the
reverse."""
