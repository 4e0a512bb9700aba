#!/usr/bin/env python3
"""Mutation check: breaks each SAFE-* rule in a temporary copy of the firmware port, runs the
suites that cover it against emulators built from that copy, and prints mutation -> caught by.

It edits only the copy (the checkout is never touched); a mutation nobody catches exits 1.
Run: .venv/bin/python scripts/mutation_check.py [--only NAME ...]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COPIED = ("firmware_ref", "rig", "provisioning", "suites", "pyproject.toml")


@dataclass(frozen=True)
class Mutation:
    name: str
    rule: str
    path: str
    old: str
    new: str
    suites: tuple[str, ...]


MUTATIONS = (
    Mutation("cmd_vel timeout 600 ms", "SAFE-CMDVEL-TIMEOUT", "firmware_ref/config.py",
             "cmd_vel_timeout_us: int = 500 * US_PER_MS",
             "cmd_vel_timeout_us: int = 600 * US_PER_MS",
             ("suites/test_timeouts.py",)),
    Mutation("nFAULT debounce 2 cycles", "SAFE-NFAULT", "firmware_ref/config.py",
             "nfault_debounce_cycles: int = 3", "nfault_debounce_cycles: int = 2",
             ("suites/test_faults.py",)),
    Mutation("watchdog 1500 ms", "SAFE-WATCHDOG", "firmware_ref/config.py",
             "watchdog_timeout_us: int = 1000 * US_PER_MS",
             "watchdog_timeout_us: int = 1500 * US_PER_MS", ("suites/test_timeouts.py",)),
    Mutation("relay fault limit 4", "SAFE-RELAY", "firmware_ref/config.py",
             "relay_fault_limit: int = 3", "relay_fault_limit: int = 4",
             ("suites/test_faults.py",)),
    Mutation("thermal critical 95 C", "SAFE-THERMAL", "firmware_ref/config.py",
             "thermal_critical_c: float = 85.0", "thermal_critical_c: float = 95.0",
             ("suites/test_faults.py",)),
    Mutation("E-stop debounce 80 ms", "SAFE-ESTOP", "firmware_ref/config.py",
             "estop_debounce_us: int = 50 * US_PER_MS", "estop_debounce_us: int = 80 * US_PER_MS",
             ("suites/test_estop_recovery.py",)),
    Mutation("recovery window 15 s", "SAFE-RECOVERY", "firmware_ref/config.py",
             "recovery_timeout_us: int = 10 * US_PER_S", "recovery_timeout_us: int = 15 * US_PER_S",
             ("suites/test_estop_recovery.py",)),
    Mutation("no clamp", "SAFE-CLAMP", "firmware_ref/safety/clamp.py",
             "    if max_rim_speed_mps(twist, geometry) <= speed_limit_mps:",
             "    if True:", ("suites/test_clamp.py",)),
)


def make_copy(dest: Path) -> None:
    for name in COPIED:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(src, dest / name)


def apply(copy: Path, m: Mutation) -> None:
    path = copy / m.path
    text = path.read_text()
    if text.count(m.old) != 1:
        raise SystemExit(f"mutation {m.name!r}: {m.path} no longer holds {m.old!r} once; "
                         "update scripts/mutation_check.py to the firmware's current text")
    path.write_text(text.replace(m.old, m.new))


def run_suites(copy: Path, m: Mutation) -> tuple[int, list[str], float]:
    report = copy / "report"
    env = {**os.environ, "PYTHONPATH": str(copy)}
    cmd = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", "--tb=no",
           f"--rig-report-dir={report}", "--rootdir", str(copy), *m.suites]
    start = time.monotonic()
    proc = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=600)
    took = time.monotonic() - start
    failed: list[str] = []
    summary = report / "summary.json"
    if summary.exists():
        doc = json.loads(summary.read_text())
        failed = [t["nodeid"] for t in doc["tests"] if t["outcome"] in ("failed", "error")]
    return proc.returncode, failed, took


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", help="mutation names (substring match)")
    args = parser.parse_args()
    chosen = [m for m in MUTATIONS if not args.only or any(o in m.name for o in args.only)]
    rows: list[tuple[Mutation, list[str], float]] = []
    for m in chosen:
        with tempfile.TemporaryDirectory(prefix="rig-mutant-") as tmp:
            copy = Path(tmp)
            make_copy(copy)
            apply(copy, m)
            status, failed, took = run_suites(copy, m)
            rows.append((m, failed, took))
            verdict = f"caught by {len(failed)} test(s)" if failed else "NOT CAUGHT"
            print(f"{m.rule:20} {m.name:26} {verdict} ({took:.0f} s, pytest status {status})",
                  flush=True)
    print()
    print(f"{'rule':20} {'mutation':26} caught by")
    for m, failed, _ in rows:
        first = ", ".join(f.split("::")[-1] for f in failed[:3]) or "NOTHING"
        more = f" (+{len(failed) - 3} more)" if len(failed) > 3 else ""
        print(f"{m.rule:20} {m.name:26} {first}{more}")
    missed = [m.name for m, failed, _ in rows if not failed]
    if missed:
        print(f"\nmutations no suite caught: {', '.join(missed)}")
        return 1
    print(f"\nall {len(rows)} mutations caught")
    return 0


if __name__ == "__main__":
    sys.exit(main())
