"""Shared ``--control ADDR`` / ``--target emu-attach:READY_FILE`` options for bench commands.

Resolves either to a bench API address; knows nothing of the operations themselves.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import click

from rig.emulator.bench_api import BenchApiError, BenchClient
from rig.errors import UsageError, UserError
from rig.target import AttachedEmulator

F = TypeVar("F", bound=Callable[..., Any])


class BenchUnreachable(UserError):
    """The bench control API could not be reached or refused the request."""


def bench_options(fn: F) -> F:
    fn = click.option(
        "--target",
        "target_spec",
        metavar="emu-attach:READY_FILE",
        help="An emulator by its ready line saved in a file (instead of --control).",
    )(fn)
    fn = click.option(
        "--control", metavar="HOST:PORT", help="The emulator's bench API (ready line 'control')."
    )(fn)
    return fn


def control_address(control: str | None, target_spec: str | None) -> str:
    if (control is None) == (target_spec is None):
        raise UsageError("give exactly one of --control HOST:PORT or --target emu-attach:FILE")
    if control is not None:
        return control
    assert target_spec is not None
    kind, sep, path = target_spec.partition(":")
    if kind != "emu-attach" or not sep or not path:
        raise UsageError(f"--target {target_spec!r}: only emu-attach:READY_FILE has a bench API")
    info = AttachedEmulator.from_file(path).info
    if info.control is None:
        raise UsageError(f"the ready line in {path} has no bench API address ('control')")
    return info.control


def connect(control: str | None, target_spec: str | None) -> BenchClient:
    address = control_address(control, target_spec)
    try:
        return BenchClient(address, timeout_s=120.0)
    except BenchApiError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise BenchUnreachable(
            f"cannot reach the bench API at {address}: {exc.strerror or exc}; is the emulator "
            "running (see its ready line's 'control')?"
        ) from None


def parse_value(text: str) -> Any:
    """``key=value`` values: null/none, true/false, int, float, else the string."""
    low = text.lower()
    if low in ("null", "none"):
        return None
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(text, 0)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def parse_pairs(pairs: tuple[str, ...]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise UsageError(f"argument {pair!r} is not KEY=VALUE (e.g. channel=K1 mode=welded)")
        out[key] = parse_value(value)
    return out
