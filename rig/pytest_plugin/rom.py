"""A target's ROM port from the suites: what a technician with the USB cable does to a board,
the same commands on an emulator and on a real bench (``provision-keys`` and ``esptool``).

- :func:`inspect_nvs` / :func:`relay_record`: the board's NVS, read through the ROM loader;
- :func:`service_relay`: ``provision-keys service clear-relay-fault`` (SAFE-RELAY "Service");
- :func:`fresh_board`: the NVS partition snapshotted (``esptool read-flash`` into a 0600 file
  in a 0700 folder: it holds the run's keys), erased (``erase-region``) so the board boots
  unprovisioned, and written back afterwards.

Entering the ROM loader stops the firmware and every command here ends with a hard reset, so
each one is a boot (the relay self-test runs): :func:`wait_booted` waits, on the board's own
telemetry, until that boot is past its self-test, stepping a stepped clock meanwhile.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rig.target import PROVISIONING, TargetError

# wall time one ROM command may take (esptool over a pty or socket on a busy 2-core host)
ROM_DEADLINE_S = 180.0
# wall time from the reset until the boot's first telemetry past its self-test
BOOT_DEADLINE_S = 60.0
TABLE_OFFSET, TABLE_LEN = 0x8000, 0xC00
# read in one go: the table and, in the default layout, the nvs partition right after it
SNAPSHOT_SPAN = 0x7000
# Before the command: reset into the ROM loader (DTR/RTS on a bench's USB bridge; the
# emulator enters it when the port opens); after: a hard reset boots the firmware again.
RESET_ARGS = ("--before", "default-reset", "--after", "hard-reset")


def _bin(name: str) -> str:
    tool = Path(sys.executable).parent / name
    return str(tool) if tool.exists() else name


def rom_port(board: Any) -> str:
    port = board.info.rom
    if PROVISIONING not in board.capabilities or not port:
        raise TargetError(f"the {board.kind} target names no ROM port (rom=PORT)")
    return str(port)


def run_rom(board: Any, argv: list[str], what: str) -> str:
    """Run one ROM command (its stdout), then wait for the boot it ends with."""
    try:
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=ROM_DEADLINE_S,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})
    finally:
        wait_booted(board)
    if proc.returncode != 0:
        # provision-keys and esptool never print a key; the tail says what failed
        raise TargetError(f"{what} failed on {board.info.rom}: {proc.stderr.strip()[-400:]}")
    return proc.stdout


def wait_booted(board: Any, deadline_s: float = BOOT_DEADLINE_S) -> Any:
    """The first telemetry datagram of the boot after a ROM command, past its self-test."""
    listener = board.telemetry_listener()
    listener.drain()
    give_up = time.monotonic() + deadline_s
    while time.monotonic() < give_up:
        message = listener.receive(0.0 if board.stepped else 0.5)
        if message is None:
            if board.stepped:
                board.wait(10)
            continue
        if message.state.name != "SAFETY_SELF_TEST":
            return message
    raise TargetError(f"the board sent no telemetry past its self-test within {deadline_s:g} s "
                      "of the reset after a ROM command")


def inspect_nvs(board: Any) -> dict[str, Any]:
    """``provision-keys inspect --json`` of the board (secrets redacted), then its boot."""
    out = run_rom(board, [_bin("provision-keys"), "inspect", "--json", rom_port(board),
                          *RESET_ARGS], "provision-keys inspect")
    doc: dict[str, Any] = json.loads(out)
    return doc


def relay_record(nvs: dict[str, Any]) -> tuple[int, int]:
    """(safety/relay_faults, safety/relay_latch) of an inspected store; absent reads 0, as
    the firmware reads it."""
    safety = nvs.get("safety", {})
    return (int(safety.get("relay_faults", {}).get("value", 0)),
            int(safety.get("relay_latch", {}).get("value", 0)))


def service_relay(board: Any) -> dict[str, Any]:
    """The technician's service: ``provision-keys service clear-relay-fault`` through the ROM
    port (count and latch to 0, verified, board reset), then its boot. Returns the tool's
    JSON: ``before`` {relay_faults, relay_latch} as read from NVS, ``written``."""
    out = run_rom(board, [_bin("provision-keys"), "service", "clear-relay-fault", "--json",
                          "--port", rom_port(board), *RESET_ARGS],
                  "provision-keys service clear-relay-fault")
    doc: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return doc


def _esptool(board: Any, *args: str, after: str = "hard-reset") -> None:
    run_rom(board, [sys.executable, "-m", "esptool", "--chip", "esp32s3", "--port",
                    rom_port(board), "--before", "default-reset", "--after", after, *args],
            f"esptool {args[0]}")


def _nvs_span(table: bytes) -> tuple[int, int]:
    """(offset, size) of the data/nvs partition labelled ``nvs`` in a partition table."""
    from firmware_ref.partitions import PartitionError, PartitionTable

    try:
        part = PartitionTable.from_binary(table, "the board's partition table").find(
            "data", "nvs", "nvs")
    except PartitionError as exc:
        raise TargetError(f"cannot snapshot the board's NVS: {exc}") from None
    return part.offset, part.size


@contextlib.contextmanager
def fresh_board(board: Any) -> Iterator[Any]:
    """``board`` unprovisioned for the body (its NVS erased through the ROM port), restored
    afterwards byte for byte (the snapshot is deleted, whatever happens)."""
    folder = Path(tempfile.mkdtemp(prefix="rig-nvs-"))  # 0700: mkdtemp's own mode
    snapshot = folder / "flash.bin"
    try:
        os.close(os.open(snapshot, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        _esptool(board, "read-flash", hex(TABLE_OFFSET), hex(SNAPSHOT_SPAN), str(snapshot))
        data = snapshot.read_bytes()
        offset, size = _nvs_span(data[:TABLE_LEN])
        if offset + size > TABLE_OFFSET + SNAPSHOT_SPAN:
            snapshot.unlink()
            os.close(os.open(snapshot, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
            _esptool(board, "read-flash", hex(offset), hex(size), str(snapshot))
            nvs = snapshot.read_bytes()
        else:
            nvs = data[offset - TABLE_OFFSET:offset - TABLE_OFFSET + size]
        part = folder / "nvs.bin"
        os.close(os.open(part, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        part.write_bytes(nvs)
        _esptool(board, "erase-region", hex(offset), hex(size))
        try:
            yield board
        finally:
            # the saved store back, byte for byte (esptool verifies the write by its MD5)
            _esptool(board, "write-flash", hex(offset), str(part))
    finally:
        shutil.rmtree(folder, ignore_errors=True)
