"""Where a report came from: the checkout's git commit and whether it had local changes, the
rig's and its tools' versions, and the command line. Written once per run (``session.json``)
by the process that renders, so a reviewer can tell which code produced which verdict.

Reads git and installed package metadata only; nothing here fails a run (an unknown value is
``None``, never a guess).
"""

from __future__ import annotations

import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

TOOLS = ("pytest", "pytest-xdist", "esptool", "python-mbedtls", "esp-idf-nvs-partition-gen",
         "textual", "jinja2", "matplotlib")
RIG_DISTRIBUTION = "esp32s3-bench-rig"
GIT_TIMEOUT_S = 10.0


def _git(root: Path, *args: str) -> str | None:
    try:
        proc = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                              timeout=GIT_TIMEOUT_S, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return proc.stdout.strip() if proc.returncode == 0 else None


def version_of(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def git_state(root: Path) -> dict[str, Any]:
    """``commit`` (full hash) and ``dirty`` (tracked files changed, or untracked ones added),
    both ``None`` outside a git checkout."""
    commit = _git(root, "rev-parse", "HEAD")
    status = _git(root, "status", "--porcelain") if commit else None
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def collect(root: Path, command_line: list[str]) -> dict[str, Any]:
    tools = {"python": platform.python_version()}
    for dist in TOOLS:
        version = version_of(dist)
        if version:
            tools[dist] = version
    return {"git": git_state(root), "rig_version": version_of(RIG_DISTRIBUTION),
            "tools": tools, "command_line": command_line}
