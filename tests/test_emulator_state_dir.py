from pathlib import Path

import pytest

from rig.emulator.state_dir import StateDir, StateDirError
from rig.errors import UserError


def test_mac_is_chosen_once_and_kept(tmp_path: Path) -> None:
    first = StateDir(tmp_path).mac()
    assert str(first).startswith("7C:DF:A1:")
    assert StateDir(tmp_path).mac() == first


def test_requested_mac_wins_and_is_remembered(tmp_path: Path) -> None:
    assert str(StateDir(tmp_path).mac("aa:bb:cc:dd:ee:ff")) == "AA:BB:CC:DD:EE:FF"
    assert str(StateDir(tmp_path).mac()) == "AA:BB:CC:DD:EE:FF"


def test_damaged_board_file_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "board.json").write_text("{nope")
    with pytest.raises(StateDirError, match="damaged"):
        StateDir(tmp_path).mac()


def test_bad_mac_is_refused(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="not 6 hex bytes"):
        StateDir(tmp_path).mac("AA:BB")


def test_unwritable_board_file_is_a_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os

    state = StateDir(tmp_path)
    real_open = os.open

    def refuse(path: object, *args: object, **kwargs: object) -> int:
        if str(path).endswith("board.json"):
            raise PermissionError(13, "Permission denied")
        return real_open(path, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "open", refuse)  # tests run as root: chmod would not stop it
    with pytest.raises(StateDirError, match=r"cannot write .*Permission denied"):
        state.mac()
