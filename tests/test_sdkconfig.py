from pathlib import Path

import pytest

from rig.sdkconfig import SdkconfigError, load_options


def test_defaults_without_a_file() -> None:
    opts = load_options(None)
    assert opts["ROBOT_ALLOW_PLAINTEXT_CTRL"] is False
    assert opts["ROBOT_AUTHORITY_IDLE_TIMEOUT_MS"] == 30000
    assert opts["ROBOT_DTLS_PORT"] == 5684
    assert opts["WIFI_SSID"] == ""


def test_file_values_override_defaults(tmp_path: Path) -> None:
    f = tmp_path / "sdkconfig"
    f.write_text('CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y\nCONFIG_WIFI_SSID="lab"\n'
                 "CONFIG_ROBOT_AUTHORITY_IDLE_TIMEOUT_MS=5000\n")
    opts = load_options(f)
    assert opts["ROBOT_ALLOW_PLAINTEXT_CTRL"] is True
    assert opts["WIFI_SSID"] == "lab"
    assert opts["ROBOT_AUTHORITY_IDLE_TIMEOUT_MS"] == 5000


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("CONFIG_NO_SUCH_OPTION=y", "undefined symbol NO_SUCH_OPTION"),
        ("CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=maybe", "not a valid value"),
        ("CONFIG_ROBOT_AUTHORITY_IDLE_TIMEOUT_MS=5", "outside the active range"),
    ],
)
def test_bad_lines_are_clear_errors(tmp_path: Path, line: str, message: str) -> None:
    f = tmp_path / "sdkconfig"
    f.write_text(line + "\n")
    with pytest.raises(SdkconfigError, match=message):
        load_options(f)


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(SdkconfigError, match="does not exist"):
        load_options(tmp_path / "nope")
