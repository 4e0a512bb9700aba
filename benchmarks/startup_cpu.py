"""CPU time (user + system, of a fresh interpreter) of the rig's start-up paths: the imports
of ``rig emulate`` (every emulator the suites start pays them) and of ``provision-keys``.

CPU time rather than wall time, so a busy machine inflates it less; runs interleave the
paths and report medians. ``--pythonpath DIR`` times another checkout (a before/after pair).

    .venv/bin/python benchmarks/startup_cpu.py [--runs 7] [--pythonpath /tmp/old-checkout]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys

PATHS = {
    "rig emulate imports": "import rig.cli, rig.commands.emulate, rig.emulator.process",
    "provision-keys imports": "import provisioning.cli",
    "bare interpreter": "pass",
}


def cpu_of(code: str, env: dict[str, str]) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd="/")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--pythonpath", default=None, help="checkout to import instead")
    args = parser.parse_args()
    env = dict(os.environ)
    if args.pythonpath:
        env["PYTHONPATH"] = args.pythonpath
    samples: dict[str, list[float]] = {name: [] for name in PATHS}
    for _ in range(args.runs):
        for name, code in PATHS.items():
            samples[name].append(cpu_of(code, env))
    for name, values in samples.items():
        print(f"{name}: {statistics.median(values) * 1000:.0f} ms CPU (median of {args.runs})")


if __name__ == "__main__":
    main()
