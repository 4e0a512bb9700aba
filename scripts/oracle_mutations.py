#!/usr/bin/env python3
"""Oracle proof: runs `rig scenarios` (the generator, no suite involved) against the firmware
port of each of the mutation check's broken copies, and prints, per mutation, whether a
divergence was found, after how many scenarios, and the shrunk pytest file it wrote.

The mutations and the way a broken copy is made are scripts/mutation_check.py's own (its
table and its Slot, imported, not copied). Only mutations of the firmware port can show up in
a scenario: the others (rosbridge, provisioning) are listed as not run.

Run: .venv/bin/python scripts/oracle_mutations.py [--only TEXT ...] [--count 60] [--seed 0]
     [--out DIR] [--json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rig.oracle.generate import run_scenarios, write_test  # noqa: E402
from rig.oracle.model import load_config  # noqa: E402
from rig.oracle.targets import WorkerTarget  # noqa: E402


def load_mutation_check() -> Any:
    spec = importlib.util.spec_from_file_location("mutation_check",
                                                  ROOT / "scripts" / "mutation_check.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["mutation_check"] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


# channels a scenario does not drive (docs/oracle.md, Limits): a mutation there cannot show
# up in one, so running 100 scenarios against it would only measure the wait
OUT_OF_REACH = {
    "NET-DTLS": "the DTLS record layer is not in a scenario",
    "NET-UDP": "plaintext UDP and telemetry are not in a scenario",
    "NET-UROS": "the micro-ROS node is not in a scenario",
    "NET-ALLOWLIST": "a scenario sets no operator allow-list",
    "NET-ROSBRIDGE": "the companion's rosbridge is not in a scenario",
    "PROV-WIFI": "the Wi-Fi provisioning portal is not in a scenario",
}


def run(only: list[str] | None, count: int, seed: int, out: Path) -> list[dict[str, Any]]:
    mc = load_mutation_check()
    mc.check_table(ROOT)
    chosen = [m for m in mc.MUTATIONS
              if not only or any(o in m.name or o == m.rule for o in only)]
    config = load_config()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="rig-oracle-mutant-") as tmp:
        slot = mc.Slot(Path(tmp) / "slot")
        for index, m in enumerate(chosen):
            row: dict[str, Any] = {"rule": m.rule, "kind": m.kind, "mutation": m.name}
            reach = OUT_OF_REACH.get(m.rule)
            if not m.path.startswith("firmware_ref/") or reach:
                why = reach or f"{m.path} is not the firmware port"
                row.update(found=None, note=f"not run: {why}")
                rows.append(row)
                print(f"  [{index + 1}/{len(chosen)}] skip   {m.rule:20} {m.name}", flush=True)
                continue
            original = slot.apply(m)
            start = time.monotonic()
            try:
                target = WorkerTarget(slot.folder, name=f"mutant {m.name}")
                try:
                    result = run_scenarios(target, config, count, seed)
                finally:
                    target.close()
            finally:
                slot.undo(m, original)
            row.update(found=bool(result.found), scenarios_run=result.scenarios,
                       seconds=round(time.monotonic() - start, 1))
            if result.found:
                f = result.found[0]
                path = write_test(f, seed, config, out, index)
                row.update(scenarios_needed=f.scenarios_needed, named=f.divergence.requirements,
                           shrunk_steps=len(f.steps), test_file=str(path),
                           summary=f.divergence.summary)
            mark = "FOUND" if result.found else "missed"
            print(f"  [{index + 1}/{len(chosen)}] {mark:6} {m.rule:20} {m.name} "
                  f"({row['seconds']:.0f} s) {json.dumps(row)}", flush=True)
            rows.append(row)
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| rule | mutation | found? | scenarios needed | named | shrunk test (steps) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        if r["found"] is None:
            lines.append(f"| {r['rule']} | {r['mutation']} | not run | | | {r['note']} |")
        elif r["found"]:
            lines.append(f"| {r['rule']} | {r['mutation']} | yes | {r['scenarios_needed']} | "
                         f"{', '.join(r['named'])} | {Path(r['test_file']).name} "
                         f"({r['shrunk_steps']}) |")
        else:
            lines.append(f"| {r['rule']} | {r['mutation']} | NO ({r['scenarios_run']} run) "
                         "| | | |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--only", nargs="*", help="rule ids or mutation names (substring)")
    parser.add_argument("--count", type=int, default=60, help="scenarios per mutation at most")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("scenarios-mutants"),
                        help="folder for the shrunk pytest files")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = parser.parse_args()
    wall = time.monotonic()
    rows = run(args.only, args.count, args.seed, args.out)
    print(json.dumps(rows, indent=1) if args.json else table(rows))
    print(f"wall time {time.monotonic() - wall:.0f} s")
    ran = [r for r in rows if r["found"] is not None]
    return 0 if ran and all(r["found"] for r in ran) else 1


if __name__ == "__main__":
    sys.exit(main())
