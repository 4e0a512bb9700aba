"""Benchmark of ``rig console``: time to the first frame and to live data, refresh rate, and
the CPU the console (and the emulator it started) use while idle.

Run: ``.venv/bin/python benchmarks/console_bench.py [--idle-s 5]``. Each measurement runs in a
fresh interpreter, so imports are cold as for a user typing ``rig console``. It drives the
app headless (Textual's test driver at 80x24); knows nothing of the panels.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

CHILD = textwrap.dedent(
    """
    import time
    T0 = time.perf_counter()
    import asyncio, json, os, sys
    from rig.commands.console import target_factory
    from rig.console.app import ConsoleApp
    from rig.console.backend import LiveBackend

    IDLE_S = float(sys.argv[1])

    def cpu_of(pid):
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    async def main():
        factory, name = target_factory(None)
        backend = LiveBackend(factory, name)
        app = ConsoleApp(backend)
        out = {}
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.pause()
            out["first_frame_s"] = time.perf_counter() - T0
            while backend.view().state in ("UNKNOWN",):
                await asyncio.sleep(0.01)
            out["live_data_s"] = time.perf_counter() - T0
            while backend.view().state != "SAFETY_NORMAL":
                await asyncio.sleep(0.01)
            out["safety_normal_s"] = time.perf_counter() - T0
            emu_pid = backend.target.process.pid
            await asyncio.sleep(1.0)
            frames0, cpu0, emu0 = app.frames, time.process_time(), cpu_of(emu_pid)
            wall0 = time.perf_counter()
            await asyncio.sleep(IDLE_S)
            wall = time.perf_counter() - wall0
            out["idle_window_s"] = wall
            out["refresh_hz"] = (app.frames - frames0) / wall
            out["console_cpu_pct"] = 100 * (time.process_time() - cpu0) / wall
            out["emulator_cpu_pct"] = 100 * (cpu_of(emu_pid) - emu0) / wall
            out["telemetry_hz"] = backend.view().links.telemetry_hz
            quit_t0 = time.perf_counter()
        out["quit_s"] = time.perf_counter() - quit_t0
        out["emulator_exit"] = backend.target.process.poll()
        print(json.dumps(out))

    asyncio.run(main())
    """
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--idle-s", type=float, default=5.0)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    root = Path(__file__).resolve().parent.parent
    results = []
    for _ in range(args.runs):
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, str(args.idle_s)], capture_output=True, text=True,
            cwd=root, env={**os.environ, "PYTHONPATH": str(root)}, timeout=120,
        )
        if proc.returncode != 0:
            sys.exit(f"benchmark run failed:\n{proc.stderr[-2000:]}")
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(f"rig console benchmark ({args.runs} runs, cold interpreter each, 80x24 headless, "
          f"idle window {args.idle_s:g} s, {os.cpu_count()} CPUs shared)")
    for key, unit in (("first_frame_s", "s"), ("live_data_s", "s"), ("safety_normal_s", "s"),
                      ("quit_s", "s"), ("refresh_hz", "Hz"), ("telemetry_hz", "Hz"),
                      ("console_cpu_pct", "% of one core"),
                      ("emulator_cpu_pct", "% of one core")):
        values = [r[key] for r in results]
        print(f"  {key:<18} median {sorted(values)[len(values) // 2]:7.2f} {unit:<14} "
              f"(min {min(values):.2f}, max {max(values):.2f})")
    stopped = all(r["emulator_exit"] is not None for r in results)
    print(f"  emulator stopped on quit: {'yes' if stopped else 'NO'}")
    worst = max(r["first_frame_s"] for r in results)
    print(f"  start < 2 s: {'yes' if worst < 2.0 else 'NO'} (worst first frame {worst:.2f} s)")


if __name__ == "__main__":
    main()
