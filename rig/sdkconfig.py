"""Loads firmware options from an sdkconfig file against firmware_ref/Kconfig.

Uses Espressif's own Kconfig implementation (esp-idf-kconfig) so an sdkconfig that works
here means the same on a real ESP-IDF build; any warning it raises becomes a clear error.
"""

from __future__ import annotations

import contextlib
import io
from importlib import resources
from pathlib import Path

import esp_kconfiglib
from esp_kconfiglib import core as kconfig_core
from esp_pylib.logger import log as esp_log

from rig.errors import UserError

OptionValue = bool | int | str


class SdkconfigError(UserError):
    """The sdkconfig file names an unknown option or gives a value the option does not take."""


def kconfig_path() -> Path:
    return Path(str(resources.files("firmware_ref").joinpath("Kconfig")))


def _symbol_value(sym: kconfig_core.Symbol) -> OptionValue:
    if sym.orig_type == kconfig_core.BOOL:
        return bool(sym.str_value == "y")
    if sym.orig_type in (kconfig_core.INT, kconfig_core.HEX):
        return int(sym.str_value, 0)
    return str(sym.str_value)


def load_options(sdkconfig: str | Path | None = None) -> dict[str, OptionValue]:
    """Every option of firmware_ref/Kconfig (without the ``CONFIG_`` prefix) with its value:
    the file's where it sets one, else the Kconfig default."""
    # esp-idf-kconfig reports problems as printed warnings/notes on both streams.
    stderr = io.StringIO()
    esp_log.set_info_stream(stderr)  # its notes (e.g. out of range) go to stdout otherwise
    try:
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(stderr):
            values = _load(sdkconfig)
    finally:
        esp_log.set_info_stream(None)
    problems = [
        line.strip()
        for line in stderr.getvalue().splitlines()
        if line.strip() and not line.startswith("Loaded configuration")
    ]
    if problems:
        raise SdkconfigError(f"{sdkconfig}: " + "; ".join(problems))
    return values


def _load(sdkconfig: str | Path | None) -> dict[str, OptionValue]:
    kconf = esp_kconfiglib.Kconfig(str(kconfig_path()), warn_to_stderr=True)
    kconf.warn_assign_undef = True
    kconf.warn_assign_override = True
    if sdkconfig is not None:
        path = Path(sdkconfig)
        if not path.is_file():
            raise SdkconfigError(f"sdkconfig file {path} does not exist")
        kconf.load_config(str(path), replace=True)
    # Values are evaluated lazily and range notes are printed then, so read them here.
    return {
        name: _symbol_value(sym)
        for name, sym in kconf.syms.items()
        if sym.nodes and sym.orig_type != kconfig_core.UNKNOWN
    }
