"""The rules every provisioned value must pass before an image is built.

Wi-Fi SSID and WPA2 passphrase, operator names and their PSK identities, the speed limit.
Pure functions over strings and numbers: no files, no board, no NVS. Messages never quote a
password.

Operator names: 1-32 characters, lower-case ASCII letters, digits, ``_``, ``.`` and ``-``,
starting with a letter or digit; the operator's PSK identity is ``op-<name>``. At most
:data:`MAX_OPERATORS` operators, each named once.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path

from firmware_ref.settings import HARD_SPEED_CAP_MPS, SPEED_CAP_F32_SLACK_MPS, speed_limit_mm_s
from firmware_ref.wifi.credentials import (
    PASSPHRASE_MAX_CHARS,
    PASSPHRASE_MIN_CHARS,
    SSID_MAX_BYTES,
    WifiProblem,
    passphrase_problem,
    ssid_problem,
)
from provisioning.errors import ValidationError

OPERATOR_IDENTITY_PREFIX = "op-"
OPERATOR_NAME_MAX_CHARS = 32
# count is a u8 in NVS and the allow-list string must stay under NVS's 4000-byte limit
MAX_OPERATORS = 64
_OPERATOR_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_.-]{0,31}$")


def validate_ssid(ssid: str) -> str:
    match ssid_problem(ssid):
        case None:
            return ssid
        case WifiProblem.SSID_EMPTY:
            raise ValidationError("--wifi-ssid is empty: an SSID has 1 to 32 bytes")
        case WifiProblem.SSID_TOO_LONG:
            size = len(ssid.encode("utf-8", "surrogatepass"))
            raise ValidationError(
                f"--wifi-ssid is {size} bytes in UTF-8: an SSID has at most {SSID_MAX_BYTES}"
            )
        case _:
            raise ValidationError(
                "--wifi-ssid contains a control character (or NUL): NVS stores it as a "
                "C string; use printable characters"
            )


def validate_passphrase(password: str) -> str:
    """A WPA2 passphrase (8-63 printable ASCII) or a raw PSK (64 hex digits)."""
    n = len(password)
    match passphrase_problem(password):
        case None:
            return password
        case WifiProblem.PSK_NOT_HEX:
            raise ValidationError(
                "--wifi-password has 64 characters, so it must be a raw PSK of 64 hex "
                "digits; a passphrase has 8 to 63 characters"
            )
        case WifiProblem.PASSPHRASE_NOT_ASCII:
            raise ValidationError(
                "--wifi-password contains a character outside printable ASCII: a WPA2 "
                "passphrase uses only printable ASCII (space to ~)"
            )
        case WifiProblem.PASSPHRASE_TOO_SHORT:
            raise ValidationError(
                f"--wifi-password is {n} characters: a WPA2 passphrase has "
                f"{PASSPHRASE_MIN_CHARS} to {PASSPHRASE_MAX_CHARS} characters (or 64 hex digits)"
            )
        case _:
            raise ValidationError(
                f"--wifi-password is {n} characters: a WPA2 passphrase has at most "
                f"{PASSPHRASE_MAX_CHARS} characters (or exactly 64 hex digits)"
            )


def validate_wifi(ssid: str | None, password: str | None) -> tuple[str, str] | None:
    if ssid is None and password is None:
        return None
    if ssid is None:
        raise ValidationError("a Wi-Fi password was given without --wifi-ssid: give both")
    if password is None:
        raise ValidationError(
            "--wifi-ssid was given without a password: add --wifi-password (or "
            "--wifi-password-file / the environment variable, see --help)"
        )
    return validate_ssid(ssid), validate_passphrase(password)


def operator_identity(name: str) -> str:
    """``op-<name>`` after checking the name's charset and length."""
    if not name:
        raise ValidationError("an operator name is empty: give 1 to 32 characters")
    if len(name) > OPERATOR_NAME_MAX_CHARS:
        raise ValidationError(
            f"operator name {name[:40]!r} is {len(name)} characters: at most "
            f"{OPERATOR_NAME_MAX_CHARS}"
        )
    if not _OPERATOR_NAME_RE.match(name):
        raise ValidationError(
            f"operator name {name!r} is not allowed: use lower-case letters, digits, "
            "'_', '.' and '-', starting with a letter or digit"
        )
    return f"{OPERATOR_IDENTITY_PREFIX}{name}"


def validate_operators(names: Sequence[str]) -> tuple[str, ...]:
    """Operator names -> their identities, in the order given; duplicates refused."""
    if len(names) > MAX_OPERATORS:
        raise ValidationError(
            f"{len(names)} operators given: at most {MAX_OPERATORS} fit the NVS allow-list"
        )
    identities: list[str] = []
    for name in names:
        identity = operator_identity(name)
        if identity in identities:
            raise ValidationError(f"operator {name!r} is given twice: name each operator once")
        identities.append(identity)
    return tuple(identities)


def parse_operators_file(text: str, source: str = "operators file") -> tuple[str, ...]:
    """One operator name per line; blank lines and ``#`` comments are ignored."""
    names: list[str] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.split("#", 1)[0].strip()
        if not stripped:
            continue
        try:
            operator_identity(stripped)
        except ValidationError as exc:
            raise ValidationError(f"{source} line {lineno}: {exc}") from None
        names.append(stripped)
    if not names:
        raise ValidationError(
            f"{source} names no operator: put one name per line (or drop the option)"
        )
    return tuple(names)


def read_operators_file(path: Path) -> tuple[str, ...]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValidationError(
            f"cannot read operators file {path}: {exc.strerror or exc}"
        ) from None
    except UnicodeDecodeError:
        raise ValidationError(f"operators file {path} is not UTF-8 text") from None
    return parse_operators_file(text, source=str(path))


def validate_speed_limit(speed_limit_mps: float) -> int:
    """The limit in m/s -> the u32 mm/s NVS stores; > 0 and <= the 1.2 m/s hard cap."""
    if not math.isfinite(speed_limit_mps):
        raise ValidationError("--speed-limit must be a number of m/s (got a non-finite value)")
    if speed_limit_mps <= 0:
        raise ValidationError(
            f"--speed-limit {speed_limit_mps:g} m/s must be above 0 (the robot could not move)"
        )
    if speed_limit_mps > HARD_SPEED_CAP_MPS + SPEED_CAP_F32_SLACK_MPS:
        raise ValidationError(
            f"--speed-limit {speed_limit_mps:g} m/s is above the {HARD_SPEED_CAP_MPS:g} m/s "
            "hard cap: give at most 1.2"
        )
    # the firmware's own rounding (nearest mm/s), so both paths store the same number
    speed_lim_mm_s = speed_limit_mm_s(speed_limit_mps)
    if speed_lim_mm_s < 1:
        raise ValidationError(
            f"--speed-limit {speed_limit_mps:g} m/s rounds to 0 mm/s: NVS stores whole mm/s; "
            "give at least 0.001"
        )
    return speed_lim_mm_s
