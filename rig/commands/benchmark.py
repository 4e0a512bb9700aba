"""``rig benchmark``: every performance figure of the issues in one run, side by side: timing
error of each safety rule against its spec, command latency per channel, DTLS handshake
against openssl, provisioning against bare esptool, UART throughput against capacity, suite
wall time with one worker and with two; then issue 20's goals as a table, each a ratio
measured in this run (suite wall against board time, -n 1 against -n 2, provision-keys
against bare esptool). Writes ``reports/<run-id>/benchmark.json``.

It reuses the project's benchmarks/*.py (run as scripts, figures parsed from their output or
imported) and the suites through ``rig bench``; it measures nothing on its own beyond timing.
"""

from __future__ import annotations

import json
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import click
from rich.console import Console
from rich.table import Table

from rig.commands.bench import project_root, run_bench
from rig.errors import UserError

TIMING_SUITES = ("test_button_press_estops or no_confirm_within_10_s or stops_500_ms or "
                 "estops_at_1000_ms or for_3_cycles_stops or thermal_ramp or released_after_30")


def _script(name: str, *args: str, timeout_s: float = 600) -> tuple[str, float]:
    path = project_root() / "benchmarks" / name
    if not path.exists():
        return f"(benchmarks/{name} is missing)", 0.0
    start = time.monotonic()
    proc = subprocess.run([sys.executable, str(path), *args], capture_output=True, text=True,
                          timeout=timeout_s, cwd=project_root())
    took = time.monotonic() - start
    if proc.returncode != 0:
        return f"(benchmarks/{name} failed: {proc.stderr.strip()[-300:]})", took
    return proc.stdout.strip(), took


def timing_errors(reports: Path) -> tuple[list[dict[str, Any]], float, Path]:
    run = run_bench(reports, extra=("-k", TIMING_SUITES), progress=False)
    rows = []
    for req in run.summary.requirements:
        for m in req.measurements:
            if m.get("spec") is None:
                continue
            rows.append({"req": req.id, "name": m["name"], "measured": m["value"],
                         "spec": m["spec"], "unit": m["unit"],
                         "error": round(m["value"] - m["spec"], 3),
                         "ratio": round(m["value"] / m["spec"], 4) if m["spec"] else None})
    return rows, run.wall_time_s, run.run_dir


def board_time_s(run_dir: Path) -> float | None:
    """Board time the run's stepped emulators went through, summed over its workers (each
    worker's part records its own emulator's)."""
    total = 0.0
    seen = False
    for part in sorted((run_dir / "parts").glob("*.json")):
        value = json.loads(part.read_text()).get("target", {}).get("board_time_s")
        if isinstance(value, int | float):
            total += value
            seen = True
    return round(total, 3) if seen else None


def full_suite_wall_time(reports: Path, workers: int = 0) -> tuple[float, bool, float | None]:
    """Wall time, verdict and summed board time of the whole suite with ``workers``."""
    run = run_bench(reports, workers=workers, progress=False)
    return run.wall_time_s, run.summary.ok, board_time_s(run.run_dir)


# The goals (issue 20), each as a ratio so a regression shows whatever the machine
SUITE_WALL_GOAL_S = 20.0  # one worker, stepped clock, 2 idle cores
SCALING_GOAL = 1.6  # -n 1 wall / -n 2 wall, same run
PROVISION_GOAL = 1.3  # provision-keys / bare esptool write-flash + verify


def provisioning_ratio(output: str) -> float | None:
    """The ratio benchmarks/provision_vs_esptool.py prints (None if it printed none)."""
    match = re.search(r"ratio provision-keys / esptool write-flash = ([0-9.]+)", output)
    return float(match.group(1)) if match else None


def goal_rows(figures: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """(figure, measured, goal, met?) for each goal of the issue the run measured."""
    rows: list[tuple[str, str, str, str]] = []
    suite = figures.get("suite", {})
    one = suite.get("workers", {}).get("1")
    two = suite.get("workers", {}).get("2")
    if one is not None:
        rows.append(("suite wall time, -n 1 (s)", f"{one['wall_s']:.1f}",
                     f"<= {SUITE_WALL_GOAL_S:g}", _met(one["wall_s"] <= SUITE_WALL_GOAL_S)))
        if one.get("wall_per_board_s") is not None:
            goal = SUITE_WALL_GOAL_S / one["board_s"] if one.get("board_s") else None
            rows.append(("suite wall / board time, -n 1", f"{one['wall_per_board_s']:.3f}",
                         "-" if goal is None else f"<= {goal:.3f}",
                         "-" if goal is None else _met(one["wall_per_board_s"] <= goal)))
    if one is not None and two is not None and two["wall_s"]:
        speedup = one["wall_s"] / two["wall_s"]
        rows.append(("-n 1 wall / -n 2 wall", f"{speedup:.2f}", f">= {SCALING_GOAL:g}",
                     _met(speedup >= SCALING_GOAL)))
    ratio = figures.get("provisioning", {}).get("ratio")
    if ratio is not None:
        rows.append(("provision-keys / esptool write-flash", f"{ratio:.2f}",
                     f"<= {PROVISION_GOAL:g}", _met(ratio <= PROVISION_GOAL)))
    return rows


def _met(ok: bool) -> str:
    return "yes" if ok else "NO"


@click.command("benchmark")
@click.option("--samples", type=click.IntRange(5, 1000), default=30, show_default=True,
              help="Samples per latency figure (medians are reported).")
@click.option("--skip-suite", is_flag=True,
              help="Do not time the full suite runs (-n 1, then -n 2).")
@click.option("--reports", "reports_dir", type=click.Path(file_okay=False, path_type=Path),
              default=None, help="Report folder (default: reports/ of the checkout).")
def benchmark(samples: int, skip_suite: bool, reports_dir: Path | None) -> None:
    """Print every performance figure (medians and ratios, one run) and write them as JSON."""
    console = Console()
    reports = reports_dir or project_root() / "reports"
    figures: dict[str, Any] = {}
    console.print("timing rules on the stepped emulator ...")
    rows, timing_wall, run_dir = timing_errors(reports)
    figures["timing_rules"] = rows
    table = Table(title="safety timing vs spec (stepped clock, one control period = 10 ms)")
    for col in ("requirement", "measurement", "measured", "spec", "error", "ratio"):
        table.add_column(col)
    for r in rows:
        table.add_row(r["req"], r["name"], f"{r['measured']:.2f} {r['unit']}",
                      f"{r['spec']:g}", f"{r['error']:+.2f}", f"{r['ratio']}")
    console.print(table)

    console.print("network: DTLS handshake vs openssl, command latency per channel ...")
    out, took = _script("net_bench.py", "--samples", str(samples), "--handshakes", "5")
    figures["network"] = {"output": out, "wall_s": round(took, 1)}
    console.print(out)

    console.print("micro-ROS UART: /cmd_vel latency, throughput vs link capacity ...")
    out, took = _script("uros_bench.py", "--samples", str(samples), "--duration", "2",
                        "--rounds", "2", "--json")
    try:
        figures["uart"] = json.loads(out.splitlines()[-1])
        lat = figures["uart"]["cmd_vel_latency"]
        sat = figures["uart"]["telemetry_saturated"]
        console.print(f"/cmd_vel -> motor p50 {lat['p50_ms']} ms (wire {lat['wire_time_ms']} ms);"
                      f" saturated link {sat['link_fraction'] * 100:.1f} % of capacity")
    except (ValueError, IndexError, KeyError):
        figures["uart"] = {"output": out}
        console.print(out)

    console.print("rosbridge: client publish -> motor latency, subscriber rates per topic ...")
    out, took = _script("rosbridge_bench.py", "--samples", str(samples), "--duration", "3",
                        "--json")
    try:
        figures["rosbridge"] = json.loads(out.splitlines()[-1])
        console.print("\n".join(out.splitlines()[:-1]))
    except (ValueError, IndexError):
        figures["rosbridge"] = {"output": out}
        console.print(out)

    console.print("provisioning vs bare esptool ...")
    out, took = _script("provision_vs_esptool.py", "--runs", "3")
    figures["provisioning"] = {"output": out, "wall_s": round(took, 1),
                               "ratio": provisioning_ratio(out)}
    console.print(out)

    figures["suite"] = {"timing_subset_wall_s": round(timing_wall, 1)}
    if not skip_suite:
        # one worker and two, one after the other in this run: the speed-up is their ratio
        runs: dict[str, Any] = {}
        for workers in (1, 2):
            console.print(f"full suite on the stepped emulator, -n {workers} ...")
            wall, ok, board = full_suite_wall_time(reports, workers)
            runs[str(workers)] = {"wall_s": round(wall, 1), "all_pass": ok, "board_s": board,
                                  "wall_per_board_s": round(wall / board, 4) if board else None}
            console.print(f"  wall {wall:.1f} s for {board} s of board time, all pass: {ok}")
        figures["suite"]["workers"] = runs
    goals = Table(title="issue 20's goals, measured in this run")
    for col in ("figure", "measured", "goal", "met"):
        goals.add_column(col)
    figures["goals"] = []
    for row in goal_rows(figures):
        goals.add_row(*row)
        figures["goals"].append(dict(zip(("figure", "measured", "goal", "met"), row,
                                         strict=True)))
    console.print(goals)
    errors = [abs(r["error"]) for r in rows if r["unit"] == "ms"]
    if errors:
        figures["timing_error_median_ms"] = statistics.median(errors)
    out_path = run_dir / "benchmark.json"
    out_path.write_text(json.dumps(figures, indent=2))
    console.print(f"figures: {out_path}")
    if not rows:
        raise UserError("the timing suites recorded no measurement; see " + str(run_dir))
