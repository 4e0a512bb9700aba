"""``rig benchmark``'s goal table: figures measured in one run, each beside its goal."""

from __future__ import annotations

import json
from pathlib import Path

from rig.commands.benchmark import board_time_s, goal_rows, provisioning_ratio

PRINTED = """rig rom-server, esptool stub, 0x6000-byte NVS image, --verify md5, median of 3 runs
  esptool write-flash     1.200 s   (runs: 1.2)
  provision-keys          1.680 s   (runs: 1.68)
  ratio provision-keys / esptool write-flash = 1.40 (goal <= 1.3)"""


def test_provisioning_ratio_is_read_from_the_benchmark_output() -> None:
    assert provisioning_ratio(PRINTED) == 1.40
    assert provisioning_ratio("(benchmarks/provision_vs_esptool.py failed: boom)") is None


def test_board_time_is_summed_over_the_workers_parts(tmp_path: Path) -> None:
    parts = tmp_path / "parts"
    parts.mkdir()
    for name, board in (("gw0", 70.25), ("gw1", 72.0)):
        (parts / f"part-{name}.json").write_text(json.dumps(
            {"worker": name, "target": {"board_time_s": board}, "records": []}))
    (parts / "part-main.json").write_text(json.dumps({"worker": "main", "records": []}))
    assert board_time_s(tmp_path) == 142.25


def test_goal_rows_put_each_ratio_beside_its_goal() -> None:
    figures = {
        "suite": {"workers": {"1": {"wall_s": 40.0, "board_s": 142.0, "wall_per_board_s": 0.2817},
                              "2": {"wall_s": 32.0, "board_s": 142.0, "wall_per_board_s": 0.2254}}},
        "provisioning": {"ratio": 1.25},
    }
    rows = {r[0]: r[1:] for r in goal_rows(figures)}
    assert rows["suite wall time, -n 1 (s)"] == ("40.0", "<= 20", "NO")
    assert rows["suite wall / board time, -n 1"] == ("0.282", "<= 0.141", "NO")
    assert rows["-n 1 wall / -n 2 wall"] == ("1.25", ">= 1.6", "NO")
    assert rows["provision-keys / esptool write-flash"] == ("1.25", "<= 1.3", "yes")


def test_goal_rows_leave_out_what_the_run_did_not_measure() -> None:
    assert goal_rows({"suite": {}, "provisioning": {"ratio": None}}) == []
