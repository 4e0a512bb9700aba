"""Snapshots of the console's screens at 80x24 and 160x50 from a frozen view (no emulator, no
clock): the layout stays readable at the smallest terminal and uses a large one."""

from __future__ import annotations

from typing import Any

import pytest
from console_fixtures import FixedBackend, fixed_view

from rig.console.app import ConsoleApp

SMALL = (80, 24)
LARGE = (160, 50)


def _app(state: str = "SAFETY_RECOVERY_PENDING") -> ConsoleApp:
    return ConsoleApp(FixedBackend(fixed_view(state)), refresh_hz=20)


@pytest.mark.parametrize("size", [SMALL, LARGE], ids=["80x24", "160x50"])
def test_main_screen_recovery_pending(snap_compare: Any, size: tuple[int, int]) -> None:
    assert snap_compare(_app(), terminal_size=size)


@pytest.mark.parametrize("size", [SMALL, LARGE], ids=["80x24", "160x50"])
def test_main_screen_estopped(snap_compare: Any, size: tuple[int, int]) -> None:
    assert snap_compare(_app("SAFETY_ESTOPPED"), terminal_size=size)


@pytest.mark.parametrize("size", [SMALL, LARGE], ids=["80x24", "160x50"])
def test_help_screen(snap_compare: Any, size: tuple[int, int]) -> None:
    assert snap_compare(_app(), terminal_size=size, press=["question_mark"])


def test_speed_limit_dialog_with_an_error(snap_compare: Any) -> None:
    assert snap_compare(_app(), terminal_size=SMALL, press=["l", "5", "enter"])


def test_fault_panel(snap_compare: Any) -> None:
    assert snap_compare(_app(), terminal_size=SMALL, press=["f"])


def test_provisioning_screen(snap_compare: Any) -> None:
    assert snap_compare(_app(), terminal_size=SMALL, press=["k"])


def test_provisioning_screen_with_wifi_masked_and_a_bad_limit(snap_compare: Any) -> None:
    """Every field filled at 80x24: the password shows as dots, a bad limit says why."""
    keys = [*"alice", "tab", *"LabNet", "tab", *"hunter2hunter2", "tab", *"9", "enter"]
    assert snap_compare(_app(), terminal_size=SMALL, press=["k", *keys])


def test_footer_at_80x24_starts_with_help(snap_compare: Any) -> None:
    """The footer keeps `? help` and ctrl+p in view at 80 columns (they list every key)."""
    assert snap_compare(_app("SAFETY_NORMAL"), terminal_size=SMALL)


def test_a_refresh_tick_after_the_screens_are_gone_does_nothing() -> None:
    # as when the refresh timer fires during shutdown, after the screen stack was emptied
    app = _app()
    assert not app.screen_stack
    app.refresh_view()
    assert app.frames == 0
