"""Every input rule of provision-keys and the message it gives."""

from __future__ import annotations

import math

import pytest

from provisioning.errors import KeyLengthError, ValidationError
from provisioning.identity import MacAddress, mac_from_identity, robot_identity
from provisioning.validate import (
    MAX_OPERATORS,
    operator_identity,
    parse_operators_file,
    validate_operators,
    validate_passphrase,
    validate_speed_limit,
    validate_ssid,
    validate_wifi,
)
from rig.errors import UsageError, UserError


def test_validation_errors_are_one_line_usage_errors() -> None:
    with pytest.raises(ValidationError) as info:
        validate_ssid("")
    assert isinstance(info.value, UserError) and isinstance(info.value, UsageError)
    assert info.value.exit_code == 2
    assert "\n" not in str(info.value)


# -- SSID -------------------------------------------------------------------------


@pytest.mark.req("PROV-WIFI")
@pytest.mark.parametrize("ssid", ["a", "x" * 32, "Café-Lab", "é" * 16, "lab net 5G"])
def test_ssid_of_1_to_32_bytes_is_accepted(ssid: str) -> None:
    assert validate_ssid(ssid) == ssid


@pytest.mark.req("PROV-WIFI")
def test_empty_ssid_is_refused() -> None:
    with pytest.raises(ValidationError, match="empty: an SSID has 1 to 32 bytes"):
        validate_ssid("")


@pytest.mark.req("PROV-WIFI")
def test_ssid_over_32_bytes_is_refused_counting_utf8_bytes() -> None:
    with pytest.raises(ValidationError, match="33 bytes in UTF-8: an SSID has at most 32"):
        validate_ssid("x" * 33)
    # 17 two-byte characters: 17 characters but 34 bytes
    with pytest.raises(ValidationError, match="34 bytes in UTF-8"):
        validate_ssid("é" * 17)


@pytest.mark.parametrize("ssid", ["lab\x00net", "lab\nnet", "tab\there", "del\x7f"])
def test_ssid_with_control_character_is_refused(ssid: str) -> None:
    with pytest.raises(ValidationError, match="control character"):
        validate_ssid(ssid)


# -- passphrase -------------------------------------------------------------------


SECRET = "s3cret-Passw0rd"


@pytest.mark.req("PROV-WIFI")
@pytest.mark.parametrize(
    "password",
    ["12345678", "x" * 63, "with space and ~!@#$%^&*()", ("0123456789abcdefABCDEF" * 3)[:64]],
)
def test_valid_passphrases_are_accepted(password: str) -> None:
    assert validate_passphrase(password) == password


@pytest.mark.req("PROV-WIFI")
def test_passphrase_shorter_than_8_is_refused() -> None:
    with pytest.raises(ValidationError, match="is 7 characters: a WPA2 passphrase has 8 to 63"):
        validate_passphrase("1234567")


@pytest.mark.req("PROV-WIFI")
def test_passphrase_of_64_non_hex_chars_is_refused() -> None:
    with pytest.raises(ValidationError, match="64 characters, so it must be a raw PSK of 64 hex"):
        validate_passphrase("g" * 64)


@pytest.mark.req("PROV-WIFI")
def test_passphrase_over_64_is_refused() -> None:
    with pytest.raises(ValidationError, match="is 65 characters: a WPA2 passphrase has at most 63"):
        validate_passphrase("a" * 65)


@pytest.mark.parametrize("password", ["pässwörd1", "tab\tinside1", "newline\n123"])
def test_passphrase_outside_printable_ascii_is_refused(password: str) -> None:
    with pytest.raises(ValidationError, match="outside printable ASCII"):
        validate_passphrase(password)


@pytest.mark.parametrize("bad", ["1234567", "ä" * 10, "g" * 64, "a" * 65])
def test_passphrase_errors_never_quote_the_password(bad: str) -> None:
    with pytest.raises(ValidationError) as info:
        validate_passphrase(bad)
    assert bad not in str(info.value)


def test_wifi_needs_both_or_neither() -> None:
    assert validate_wifi(None, None) is None
    assert validate_wifi("lab", SECRET) == ("lab", SECRET)
    with pytest.raises(ValidationError, match="without --wifi-ssid"):
        validate_wifi(None, SECRET)
    with pytest.raises(ValidationError, match="without a password"):
        validate_wifi("lab", None)


# -- operators --------------------------------------------------------------------


@pytest.mark.req("PROV-OPS")
def test_operator_identity_format() -> None:
    assert operator_identity("alice") == "op-alice"
    assert operator_identity("bob.smith-2_x") == "op-bob.smith-2_x"
    assert operator_identity("a" * 32) == "op-" + "a" * 32


@pytest.mark.req("PROV-OPS")
@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("", "empty"),
        ("a" * 33, "33 characters: at most 32"),
        ("Alice", "not allowed: use lower-case"),
        ("-alice", "not allowed"),
        ("al ice", "not allowed"),
        ("al/ice", "not allowed"),
        ("ålice", "not allowed"),
    ],
)
def test_bad_operator_names_are_refused(name: str, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        operator_identity(name)


@pytest.mark.req("PROV-OPS")
def test_duplicate_operator_is_refused() -> None:
    with pytest.raises(ValidationError, match="'alice' is given twice"):
        validate_operators(["alice", "bob", "alice"])


def test_too_many_operators_are_refused() -> None:
    names = [f"op{n}" for n in range(MAX_OPERATORS + 1)]
    with pytest.raises(ValidationError, match=f"{MAX_OPERATORS + 1} operators given"):
        validate_operators(names)
    assert len(validate_operators(names[:-1])) == MAX_OPERATORS


def test_operators_file_skips_comments_and_blank_lines() -> None:
    text = "# team\nalice\n\n  bob  # night shift\n"
    assert parse_operators_file(text) == ("alice", "bob")


def test_operators_file_reports_the_bad_line() -> None:
    with pytest.raises(ValidationError, match=r"ops\.txt line 3: operator name 'Bad Name'"):
        parse_operators_file("alice\n\nBad Name\n", source="ops.txt")
    with pytest.raises(ValidationError, match="names no operator"):
        parse_operators_file("# nobody\n\n")


# -- speed limit ------------------------------------------------------------------


@pytest.mark.req("SAFE-CLAMP")
@pytest.mark.parametrize(("mps", "mm_s"), [(1.2, 1200), (1.0, 1000), (0.5, 500), (0.001, 1)])
def test_speed_limit_in_range_becomes_mm_per_s(mps: float, mm_s: int) -> None:
    assert validate_speed_limit(mps) == mm_s


@pytest.mark.req("SAFE-CLAMP")
@pytest.mark.parametrize("mps", [1.2000001, 1.5, 100.0])
def test_speed_limit_above_hard_cap_is_refused(mps: float) -> None:
    with pytest.raises(ValidationError, match=r"above the 1\.2 m/s hard cap"):
        validate_speed_limit(mps)


@pytest.mark.parametrize("mps", [0.0, -0.1])
def test_speed_limit_of_zero_or_less_is_refused(mps: float) -> None:
    with pytest.raises(ValidationError, match="must be above 0"):
        validate_speed_limit(mps)


@pytest.mark.parametrize("mps", [math.nan, math.inf, -math.inf])
def test_speed_limit_must_be_finite(mps: float) -> None:
    with pytest.raises(ValidationError, match="non-finite"):
        validate_speed_limit(mps)


def test_speed_limit_that_rounds_to_zero_is_refused() -> None:
    with pytest.raises(ValidationError, match="rounds to 0 mm/s"):
        validate_speed_limit(0.0004)


# -- MAC and identity -------------------------------------------------------------


@pytest.mark.req("PROV-PSK")
@pytest.mark.parametrize(
    "text",
    [
        "AA:BB:CC:DD:EE:FE",
        "aa:bb:cc:dd:ee:fe",
        "aa-bb-cc-dd-ee-fe",
        "AABBCCDDEEFE",
        " AA:BB:CC:DD:EE:FE\n",
    ],
)
def test_mac_forms_give_the_upper_case_identity(text: str) -> None:
    mac = MacAddress.parse(text)
    assert str(mac) == "AA:BB:CC:DD:EE:FE"
    assert robot_identity(mac) == "robot-AABBCCDDEEFE"
    assert mac_from_identity("robot-AABBCCDDEEFE") == mac


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("AA:BB:CC:DD:EE", "not 6 hex bytes"),
        ("AA:BB:CC:DD:EE:FF:00", "not 6 hex bytes"),
        ("AA:BB-CC:DD:EE:FF", "not 6 hex bytes"),
        ("GG:BB:CC:DD:EE:FF", "not 6 hex bytes"),
        ("01:BB:CC:DD:EE:FF", "multicast"),
        ("00:00:00:00:00:00", "not a board's"),
    ],
)
def test_bad_macs_are_refused(text: str, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        MacAddress.parse(text)


def test_identity_must_be_robot_prefix_and_upper_case() -> None:
    with pytest.raises(ValidationError, match="not a robot identity"):
        mac_from_identity("op-alice")
    with pytest.raises(ValidationError, match="upper-case"):
        mac_from_identity("robot-aabbccddeefe")


def test_key_length_errors_subclass_validation() -> None:
    assert issubclass(KeyLengthError, ValidationError)
