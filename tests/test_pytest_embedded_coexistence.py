"""The rig's pytest plugin loads beside Espressif's pytest-embedded: no option or fixture of
ours clashes with theirs (theirs has ``--target`` and a ``target`` fixture)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_suites_collect_with_pytest_embedded_loaded() -> None:
    # a dev dependency: missing means the environment is wrong, not that the test may skip
    assert importlib.util.find_spec("pytest_embedded") is not None, "pip install -e '.[dev]'"
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider",
         "-p", "no:labgrid", "-p", "pytest_embedded",
         "--collect-only", "-q", "--rig-target=emu", "--rig-clock=stepped",
         "--embedded-services=esp", "--rootdir", str(ROOT), str(ROOT / "suites")],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-3000:]
    assert "conflicting option string" not in out
    assert "suites/test_clamp.py::" in run.stdout and " tests collected" in run.stdout


def test_the_board_fixture_is_ours_and_target_is_left_to_pytest_embedded() -> None:
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider",
         "-p", "no:labgrid", "-p", "pytest_embedded",
         "--fixtures", "-q", "--rootdir", str(ROOT), str(ROOT / "suites" / "test_clamp.py")],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert run.returncode == 0, (run.stdout + run.stderr)[-3000:]
    lines = run.stdout.splitlines()
    # each fixture line names where it comes from: ours from rig/pytest_plugin
    board = [ln for ln in lines if ln.startswith("board ")]
    target = [ln for ln in lines if ln.startswith("target ")]
    assert board and "rig" in board[0], board
    assert target and "pytest_embedded" in target[0], target
