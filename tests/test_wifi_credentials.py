"""The captive portal, provision-keys and the NVS reader share one credential rule."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from firmware_ref.nvs.settings_store import valid_wifi_password, valid_wifi_ssid
from firmware_ref.wifi.credentials import WifiProblem, passphrase_problem, ssid_problem
from firmware_ref.wifi.portal import FormError, check_passphrase, check_ssid
from provisioning.errors import ValidationError
from provisioning.validate import validate_passphrase, validate_ssid


def _accepts(check: object, value: str, error: type[Exception]) -> bool:
    try:
        check(value)  # type: ignore[operator]
    except error:
        return False
    return True


@given(st.text(max_size=70))
def test_every_entry_point_agrees_on_passphrases(p: str) -> None:
    ok = passphrase_problem(p) is None
    assert _accepts(check_passphrase, p, FormError) is ok
    assert _accepts(validate_passphrase, p, ValidationError) is ok
    assert valid_wifi_password(p) is ok


@given(st.text(max_size=40))
def test_every_entry_point_agrees_on_ssids(s: str) -> None:
    ok = ssid_problem(s) is None
    assert _accepts(check_ssid, s, FormError) is ok
    assert _accepts(validate_ssid, s, ValidationError) is ok
    assert valid_wifi_ssid(s) is ok


def test_the_edges() -> None:
    assert passphrase_problem("a" * 8) is None and passphrase_problem("a" * 63) is None
    assert passphrase_problem("a" * 7) is WifiProblem.PASSPHRASE_TOO_SHORT
    assert passphrase_problem("a" * 65) is WifiProblem.PASSPHRASE_TOO_LONG
    assert passphrase_problem("0F" * 32) is None
    assert passphrase_problem("g" * 64) is WifiProblem.PSK_NOT_HEX
    assert passphrase_problem("pässword") is WifiProblem.PASSPHRASE_NOT_ASCII
    assert ssid_problem("") is WifiProblem.SSID_EMPTY
    assert ssid_problem("é" * 16) is None and ssid_problem("é" * 17) is WifiProblem.SSID_TOO_LONG
    assert ssid_problem("lab\x00") is WifiProblem.SSID_CONTROL_CHAR
