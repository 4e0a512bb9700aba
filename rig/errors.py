"""Errors a user can act on, and the one place that turns them into a line and an exit code.

Every CLI entry point runs through :func:`run_cli`, so no traceback (which could carry a key
in a local variable's repr) ever reaches the terminal for an expected failure.

The classes are the provisioning tool's (:mod:`provisioning.errors`): the bench and the tool
share one hierarchy, so a provisioning failure inside a ``rig`` command (a bad ``--mac``)
prints one line and exits 2 as well. ``rig`` may import ``provisioning``, never the reverse.
"""

from __future__ import annotations

from provisioning.errors import UsageError, UserError, fail, run_cli

__all__ = ["UsageError", "UserError", "fail", "run_cli"]
