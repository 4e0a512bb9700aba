#!/usr/bin/env python3
"""Mutation check: proves the HIL suites can fail. It breaks each requirement's rule in a
temporary copy of the project (firmware port, provisioning, rig, suites), runs only the suite
tests tagged with that requirement id against emulators built from the copy, and counts a
mutation as caught only when one of those tagged tests FAILS (a setup error, such as an
emulator that does not start, is not a catch; a timeout is reported as such).

Before any mutation, a baseline run of every suite on the unmodified copy must pass: if it
fails, the check stops with the reason. Every requirement id has at least two mutations, one
of them a change of logic; timing constants are both shortened and lengthened.

Each mutation is a text replacement whose ``old`` text must occur exactly once in its file,
so a refactor that moves or rewrites the code makes the check fail loudly instead of silently
testing nothing: point the table below at the new place.

It prints rule -> mutation -> caught by which tests, its wall time, and exits 1 if a mutation
went uncaught (2 if the baseline or the table is broken). The checkout is never modified.

Run: .venv/bin/python scripts/mutation_check.py [--only TEXT ...] [--jobs 2] [--timeout 300]
"""

from __future__ import annotations

import argparse
import compileall
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COPIED = ("firmware_ref", "rig", "provisioning", "suites", "pyproject.toml")
# pytest plugins the suites do not use; loading them costs seconds per run on a small runner
UNUSED_PLUGINS = ("textual-snapshot", "syrupy", "hypothesispytest", "xdist.looponfail")

# the files the table points at (easy to re-point after a module move)
CONFIG = "firmware_ref/config.py"
KCONFIG = "firmware_ref/Kconfig"  # the emulator builds from its defaults (they win over CONFIG)
CORE = "firmware_ref/safety/core.py"
CLAMP = "firmware_ref/safety/clamp.py"
THERMAL = "firmware_ref/safety/thermal.py"
AUTHORITY = "firmware_ref/net/authority.py"
DTLS = "firmware_ref/net/dtls_server.py"
UDP = "firmware_ref/net/udp_plain.py"
NVS_SETTINGS = "firmware_ref/nvs/settings_store.py"
UROS_NODE = "firmware_ref/uros/node.py"
WIFI_MANAGER = "firmware_ref/wifi/manager.py"
ROSBRIDGE = "rig/companion/rosbridge.py"
PROV_KEYS = "provisioning/keys.py"
PROV_IDENTITY = "provisioning/identity.py"
PROV_IMAGE = "provisioning/image.py"


@dataclass(frozen=True)
class Mutation:
    rule: str  # the requirement id whose tagged tests must catch it
    kind: str  # "logic", "shorter", "longer" (timing/limit constants) or "value"
    name: str
    path: str
    old: str
    new: str


M = Mutation
MUTATIONS: tuple[Mutation, ...] = (
    # SAFE-CLAMP
    M("SAFE-CLAMP", "logic", "no clamp", CLAMP,
      "    if max_rim_speed_mps(twist, geometry) <= speed_limit_mps:", "    if True:"),
    M("SAFE-CLAMP", "logic", "hard cap not enforced", CLAMP,
      "    if speed_limit_mps > HARD_SPEED_CAP_MPS + SPEED_CAP_F32_SLACK_MPS:", "    if False:"),
    # SAFE-ESTOP
    M("SAFE-ESTOP", "shorter", "debounce 30 ms", CONFIG,
      "estop_debounce_us: int = 50 * US_PER_MS", "estop_debounce_us: int = 30 * US_PER_MS"),
    M("SAFE-ESTOP", "longer", "debounce 80 ms", CONFIG,
      "estop_debounce_us: int = 50 * US_PER_MS", "estop_debounce_us: int = 80 * US_PER_MS"),
    M("SAFE-ESTOP", "logic", "cmd_vel accepted while ESTOPPED", CORE,
      "        if self.state is not S.SAFETY_NORMAL:\n            self.counters.cmd_refused += 1",
      "        if self.state not in (S.SAFETY_NORMAL, S.SAFETY_ESTOPPED):\n"
      "            self.counters.cmd_refused += 1"),
    # SAFE-RECOVERY
    M("SAFE-RECOVERY", "shorter", "window 9 s", CONFIG,
      "recovery_timeout_us: int = 10 * US_PER_S", "recovery_timeout_us: int = 9 * US_PER_S"),
    M("SAFE-RECOVERY", "longer", "window 15 s", CONFIG,
      "recovery_timeout_us: int = 10 * US_PER_S", "recovery_timeout_us: int = 15 * US_PER_S"),
    M("SAFE-RECOVERY", "logic", "release skips the confirm", CORE,
      '            self.safety_reset(source="button")',
      '            self._enter(S.SAFETY_NORMAL, R.CONFIRMED, source="button")'),
    # SAFE-CMDVEL-TIMEOUT
    M("SAFE-CMDVEL-TIMEOUT", "shorter", "timeout 400 ms", CONFIG,
      "cmd_vel_timeout_us: int = 500 * US_PER_MS", "cmd_vel_timeout_us: int = 400 * US_PER_MS"),
    M("SAFE-CMDVEL-TIMEOUT", "longer", "timeout 600 ms", CONFIG,
      "cmd_vel_timeout_us: int = 500 * US_PER_MS", "cmd_vel_timeout_us: int = 600 * US_PER_MS"),
    M("SAFE-CMDVEL-TIMEOUT", "logic", "timeout never enforced", CORE,
      "        if now - cmd.t_us >= self.config.cmd_vel_timeout_us:", "        if False:"),
    # SAFE-WATCHDOG
    M("SAFE-WATCHDOG", "shorter", "watchdog 800 ms", CONFIG,
      "watchdog_timeout_us: int = 1000 * US_PER_MS", "watchdog_timeout_us: int = 800 * US_PER_MS"),
    M("SAFE-WATCHDOG", "longer", "watchdog 1500 ms", CONFIG,
      "watchdog_timeout_us: int = 1000 * US_PER_MS",
      "watchdog_timeout_us: int = 1500 * US_PER_MS"),
    M("SAFE-WATCHDOG", "logic", "watchdog armed at boot", CORE,
      "self.watchdog = Watchdog(scheduler, config.watchdog_timeout_us, self._watchdog_expired)",
      "self.watchdog = Watchdog(scheduler, config.watchdog_timeout_us, self._watchdog_expired)"
      "\n        self.watchdog.safety_feed_watchdog()"),
    # SAFE-RELAY
    M("SAFE-RELAY", "shorter", "latch after 2 faults", CONFIG,
      "relay_fault_limit: int = 3", "relay_fault_limit: int = 2"),
    M("SAFE-RELAY", "longer", "latch after 4 faults", CONFIG,
      "relay_fault_limit: int = 3", "relay_fault_limit: int = 4"),
    M("SAFE-RELAY", "logic", "latch not restored across power cycles", CORE,
      "settings.relay_fault_latched or self.relay_fault_count >= self.config.relay_fault_limit",
      "False"),
    # SAFE-NFAULT
    M("SAFE-NFAULT", "shorter", "debounce 2 cycles", CONFIG,
      "nfault_debounce_cycles: int = 3", "nfault_debounce_cycles: int = 2"),
    M("SAFE-NFAULT", "longer", "debounce 4 cycles", CONFIG,
      "nfault_debounce_cycles: int = 3", "nfault_debounce_cycles: int = 4"),
    M("SAFE-NFAULT", "logic", "debounced nFAULT ignored", CORE,
      "        if fired is not None:\n            self.counters.nfault_events += 1",
      "        if False:\n            self.counters.nfault_events += 1"),
    # SAFE-THERMAL
    M("SAFE-THERMAL", "shorter", "warning at 65 C", CONFIG,
      "thermal_warning_c: float = 70.0", "thermal_warning_c: float = 65.0"),
    M("SAFE-THERMAL", "longer", "critical at 95 C", CONFIG,
      "thermal_critical_c: float = 85.0", "thermal_critical_c: float = 95.0"),
    M("SAFE-THERMAL", "logic", "no hysteresis below critical", THERMAL,
      "        elif t < cfg.thermal_critical_clear_c:\n            self.critical = False",
      "        else:\n            self.critical = False"),
    # NET-UROS
    M("NET-UROS", "logic", "/cmd_vel linear.x ignored", UROS_NODE,
      '                float(twist["linear"]["x"]),', "                0.0,"),
    M("NET-UROS", "value", "IMU topic renamed", UROS_NODE,
      'TOPIC_IMU = "/imu/data"', 'TOPIC_IMU = "/imu"'),
    # NET-DTLS
    M("NET-DTLS", "logic", "a CBC suite accepted", DTLS,
      '    "TLS-PSK-WITH-AES-256-GCM-SHA384",\n)',
      '    "TLS-PSK-WITH-AES-256-GCM-SHA384",\n    "TLS-PSK-WITH-AES-128-CBC-SHA256",\n)'),
    M("NET-DTLS", "logic", "state kept before the cookie exchange", DTLS,
      "self.counters.hello_verify_sent += 1",
      "self.counters.hello_verify_sent += 1\n            self._conns[addr] = conn"),
    # NET-AUTH
    M("NET-AUTH", "shorter", "idle release 20 s", KCONFIG,
      "range 1000 600000\n        default 30000", "range 1000 600000\n        default 20000"),
    M("NET-AUTH", "longer", "idle release 40 s", KCONFIG,
      "range 1000 600000\n        default 30000", "range 1000 600000\n        default 40000"),
    M("NET-AUTH", "logic", "second client granted while authority is held", AUTHORITY,
      "            holder.last_command_us = now\n"
      "            return AuthorityDecision.HELD\n"
      "        self.counters.refused_not_authority += 1\n"
      "        return AuthorityDecision.NOT_AUTHORITY",
      "            holder.last_command_us = now\n"
      "            return AuthorityDecision.HELD\n"
      "        return AuthorityDecision.HELD"),
    # NET-ALLOWLIST
    M("NET-ALLOWLIST", "logic", "allow-list ignored", AUTHORITY,
      "        return allow is None or identity in allow", "        return True"),
    M("NET-ALLOWLIST", "logic", "allow-list not read from NVS", NVS_SETTINGS,
      "        found = self._get(NS_OPERATORS, KEY_ALLOWLIST)", "        found = None"),
    # NET-UDP
    M("NET-UDP", "logic", "plaintext commands accepted with the option off", UDP,
      "        if not self.allow_plaintext_ctrl:", "        if False:"),
    M("NET-UDP", "shorter", "telemetry period 40 ms (25 Hz)", KCONFIG,
      "range 1 100\n        default 20\n", "range 1 100\n        default 25\n"),
    # NET-ROSBRIDGE
    M("NET-ROSBRIDGE", "logic", "rosbridge auth secret ignored", ROSBRIDGE,
      "        self.authenticated = auth_secret is None\n",
      "        self.authenticated = True\n"),
    M("NET-ROSBRIDGE", "logic", "board samples not forwarded to subscribers", ROSBRIDGE,
      "        sub.queue.append(dict(value))\n", "        pass\n"),
    # PROV-PSK
    M("PROV-PSK", "shorter", "15-byte key accepted", PROV_KEYS,
      "MIN_KEY_BYTES = 16", "MIN_KEY_BYTES = 15"),
    M("PROV-PSK", "logic", "identity in lower-case hex", PROV_IDENTITY,
      "        return self.octets.hex().upper()", "        return self.octets.hex()"),
    # PROV-WIFI
    M("PROV-WIFI", "logic", "Wi-Fi password written without the SSID", PROV_IMAGE,
      '                "ssid": NvsValue("string", self.wifi_ssid),\n', ""),
    M("PROV-WIFI", "value", "portal AP SSID prefix changed", WIFI_MANAGER,
      'AP_SSID_PREFIX = "RobotPlatform_"', 'AP_SSID_PREFIX = "Robot_"'),
    # PROV-OPS
    M("PROV-OPS", "logic", "allow-list not provisioned", PROV_IMAGE,
      '            ops["allowlist"] = NvsValue("string", "\\n".join(allow))', "            pass"),
    M("PROV-OPS", "logic", "allow-list names only the first operator", PROV_IMAGE,
      '"\\n".join(allow)', '"\\n".join(allow[:1])'),
)


@dataclass
class Outcome:
    mutation: Mutation
    caught_by: list[str] = field(default_factory=list)
    other_failures: list[str] = field(default_factory=list)  # failed but not tagged (not a catch)
    errors: list[str] = field(default_factory=list)
    timed_out: bool = False
    status: int | None = None
    took_s: float = 0.0
    tail: str = ""

    @property
    def caught(self) -> bool:
        return bool(self.caught_by) and not self.timed_out


class TableError(Exception):
    """The mutation table no longer matches the code (an ``old`` text is missing or repeated)."""


def check_table(root: Path) -> None:
    problems = []
    for m in MUTATIONS:
        path = root / m.path
        count = path.read_text().count(m.old) if path.exists() else -1
        if count != 1:
            where = "file missing" if count < 0 else f"found {count} times"
            problems.append(f"{m.rule} / {m.name}: {m.path}: {m.old!r} ({where})")
    sys.path.insert(0, str(root))
    from rig.pytest_plugin.requirements import REQUIREMENTS

    for rid in REQUIREMENTS:
        mine = [m for m in MUTATIONS if m.rule == rid]
        if len(mine) < 2 or not any(m.kind == "logic" for m in mine):
            problems.append(f"{rid}: needs at least two mutations, one of them logic")
    for m in MUTATIONS:
        if m.rule not in REQUIREMENTS:
            problems.append(f"{m.name}: unknown requirement id {m.rule}")
    if problems:
        raise TableError("the mutation table no longer matches the code; re-point these in "
                         "scripts/mutation_check.py:\n  " + "\n  ".join(problems))


def make_copy(dest: Path) -> None:
    dest.mkdir(parents=True)
    for name in COPIED:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        else:
            shutil.copy2(src, dest / name)
    # bytecode for the copy: with PYTHONDONTWRITEBYTECODE set (as on many CI images) every
    # pytest and emulator process of every mutation run would compile the project again; a
    # mutated file's fresh mtime makes Python compile that one file from source instead
    compileall.compile_dir(str(dest), quiet=1, workers=0)


class Slot:
    """One reusable copy of the project; mutations are applied and undone in place."""

    _stamp = 0
    _stamp_lock = threading.Lock()

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        make_copy(folder)

    def _write(self, path: Path, text: str) -> None:
        path.write_text(text)
        # a fresh mtime each write: a .pyc is trusted by mtime + size, and a mutation and its
        # undo can have the same size within the same second
        with Slot._stamp_lock:
            Slot._stamp += 1
            stamp = int(time.time()) + Slot._stamp
        os.utime(path, (stamp, stamp))

    def apply(self, m: Mutation) -> str:
        path = self.folder / m.path
        original = path.read_text()
        if original.count(m.old) != 1:
            raise TableError(f"{m.name}: {m.path} does not hold {m.old!r} exactly once")
        self._write(path, original.replace(m.old, m.new))
        return original

    def undo(self, m: Mutation, original: str) -> None:
        self._write(self.folder / m.path, original)


def run_pytest(folder: Path, args: list[str], junit: Path, timeout_s: float
               ) -> tuple[int | None, str, float]:
    """(exit status or None on timeout, output tail, seconds); the whole process group
    (pytest, its emulators) is killed on a timeout."""
    env = {**os.environ, "PYTHONPATH": str(folder)}
    env.pop("PYTEST_ADDOPTS", None)
    env.pop("PYTEST_XDIST_WORKER", None)
    off = [a for name in UNUSED_PLUGINS for a in ("-p", f"no:{name}")]
    cmd = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *off, "-q", "--tb=line",
           "--rootdir", str(folder), f"--junitxml={junit}", "-o", "junit_family=xunit1",
           *args]
    start = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=folder, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=timeout_s)
        status: int | None = proc.returncode
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        status = None
    return status, (out or "")[-3000:], time.monotonic() - start


def junit_results(junit: Path) -> list[tuple[str, str, set[str]]]:
    """(test id, outcome, req ids) per test case; outcome is passed/failed/error/skipped."""
    if not junit.exists():
        return []
    results = []
    for case in ET.parse(junit).getroot().iter("testcase"):
        name = f"{case.get('classname', '')}::{case.get('name', '')}"
        reqs = {p.get("value", "") for p in case.iter("property") if p.get("name") == "req"}
        outcome = "passed"
        for tag in ("failure", "error", "skipped"):
            if case.find(tag) is not None:
                outcome = {"failure": "failed", "error": "error", "skipped": "skipped"}[tag]
                break
        results.append((name, outcome, reqs))
    return results


def run_mutation(slot: Slot, m: Mutation, index: int, timeout_s: float) -> Outcome:
    junit = slot.folder / f"junit-{index}.xml"
    original = slot.apply(m)
    try:
        status, tail, took = run_pytest(
            slot.folder, ["-x", "-p", "no:xdist", "--rig-req", m.rule, "suites"], junit,
            timeout_s)
    finally:
        slot.undo(m, original)
    return judge(m, junit_results(junit), status, took, tail)


def judge(m: Mutation, results: list[tuple[str, str, set[str]]], status: int | None,
          took_s: float = 0.0, tail: str = "") -> Outcome:
    """Only a failing test tagged with the mutated rule catches it: a setup error (an emulator
    that does not start) or a failure of some other rule's test does not."""
    out = Outcome(m, status=status, took_s=took_s, tail=tail, timed_out=status is None)
    for name, outcome, reqs in results:
        if outcome == "failed":
            (out.caught_by if m.rule in reqs else out.other_failures).append(name)
        elif outcome == "error":
            out.errors.append(name)
    return out


def baseline(slot: Slot, timeout_s: float) -> None:
    """Every suite must pass on the unmodified copy before any mutation means something."""
    junit = slot.folder / "junit-baseline.xml"
    status, tail, took = run_pytest(slot.folder, ["-n", "2", "suites"], junit, timeout_s)
    results = junit_results(junit)
    bad = [f"{name} ({outcome})" for name, outcome, _ in results
           if outcome in ("failed", "error")]
    if status is None:
        raise SystemExit(f"baseline: the suites did not finish within {timeout_s:g} s; "
                         f"nothing was mutated\n{tail}")
    if status != 0 or bad or not results:
        why = ", ".join(bad) if bad else f"pytest exit status {status}, no failing test recorded"
        raise SystemExit(f"baseline failed before any mutation (so no catch would mean "
                         f"anything): {why}\n{tail}")
    untested = sorted({m.rule for m in MUTATIONS}
                      - {r for _, outcome, reqs in results if outcome == "passed" for r in reqs})
    if untested:
        raise SystemExit(f"baseline: no passing test tagged {', '.join(untested)}")
    print(f"baseline: {len(results)} suite tests passed on the unmodified copy ({took:.0f} s)",
          flush=True)


def describe(o: Outcome) -> str:
    if o.timed_out:
        return f"TIMEOUT after {o.took_s:.0f} s"
    if o.caught:
        return ", ".join(n.split("::")[-1] for n in o.caught_by)
    why = "NOT CAUGHT"
    if o.other_failures:
        why += f" (only untagged tests failed: {', '.join(o.other_failures)})"
    if o.errors:
        why += f" (setup errors, not a catch: {', '.join(e.split('::')[-1] for e in o.errors)})"
    return why


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", help="rule ids or mutation names (substring)")
    parser.add_argument("--jobs", type=int, default=2, help="mutations run at a time")
    parser.add_argument("--timeout", type=float, default=300.0,
                        help="seconds per mutation run (and for the baseline)")
    parser.add_argument("--no-baseline", action="store_true",
                        help="skip the baseline (only when you just ran it)")
    args = parser.parse_args()
    wall = time.monotonic()
    try:
        check_table(ROOT)
    except TableError as exc:
        print(exc, file=sys.stderr)
        return 2
    chosen = [m for m in MUTATIONS
              if not args.only or any(o in m.name or o == m.rule for o in args.only)]
    if not chosen:
        print("no mutation matches --only", file=sys.stderr)
        return 2
    jobs = max(1, min(args.jobs, len(chosen)))
    with tempfile.TemporaryDirectory(prefix="rig-mutant-") as tmp:
        slots = [Slot(Path(tmp) / f"slot{i}") for i in range(jobs)]
        if not args.no_baseline:
            baseline(slots[0], args.timeout)
        todo: queue.Queue[tuple[int, Mutation]] = queue.Queue()
        for i, m in enumerate(chosen):
            todo.put((i, m))
        results: dict[int, Outcome] = {}
        lock = threading.Lock()

        def worker(slot: Slot) -> None:
            while True:
                try:
                    i, m = todo.get_nowait()
                except queue.Empty:
                    return
                o = run_mutation(slot, m, i, args.timeout)
                with lock:
                    results[i] = o
                    mark = "caught" if o.caught else "MISSED"
                    print(f"  [{len(results):2}/{len(chosen)}] {mark:6} {m.rule:20} {m.name} "
                          f"({o.took_s:.0f} s)", flush=True)

        threads = [threading.Thread(target=worker, args=(s,)) for s in slots]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    rows = [results[i] for i in sorted(results)]
    print(f"\n{'rule':20} {'kind':8} {'mutation':46} caught by")
    for o in rows:
        m = o.mutation
        print(f"{m.rule:20} {m.kind:8} {m.name:46} {describe(o)}")
    missed = [o for o in rows if not o.caught]
    for o in missed:
        print(f"\n--- {o.mutation.rule} / {o.mutation.name}: pytest status {o.status}\n{o.tail}")
    print(f"\nmutation check wall time: {time.monotonic() - wall:.0f} s "
          f"({len(rows)} mutations, {jobs} at a time)")
    if missed:
        print(f"{len(missed)} mutation(s) not caught by a test tagged with their rule: "
              + ", ".join(f"{o.mutation.rule}/{o.mutation.name}" for o in missed))
        return 1
    print(f"all {len(rows)} mutations caught by tests tagged with their rule")
    return 0


if __name__ == "__main__":
    sys.exit(main())
