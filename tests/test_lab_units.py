"""rig.lab without a lab: the exporter YAML, resolving a place's resources through labgrid's
target factory, waiting for / skipping a held place, and the report's per-board section."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from rig.lab.client import HeldPlaces, LabClient, LabError, PlaceBusy, PlaceLock, board_info
from rig.lab.config import exporter_config
from rig.report.render import load_boards
from rig.target import parse_board_spec

SPEC = ("uart=/dev/pts/7,rom=socket://127.0.0.1:4001,host=127.0.0.1,dtls_port=5000,"
        "command_port=5001,telemetry_port=5002,bench=127.0.0.1:5003,mac=7C:DF:A1:00:00:01")


def test_exporter_config_exports_the_uart_through_ser2net_and_the_rig_resource() -> None:
    text = exporter_config({"board-1": parse_board_spec(SPEC)})
    # the exporter reads its file as a Jinja2 template: a '# ' line would be a statement
    assert not any(line.startswith("# ") for line in text.splitlines())
    group = yaml.safe_load(text)["board-1"]
    assert group["uart"] == {"cls": "RawSerialPort", "port": "/dev/pts/7", "speed": 921600}
    assert group["rom"]["cls"] == "NetworkSerialPort"
    assert (group["rom"]["port"], group["rom"]["protocol"]) == (4001, "raw")
    net = group["network"]
    assert net["cls"] == "RigBoardNetwork"
    assert (net["dtls_port"], net["telemetry_port"], net["bench"]) == (5000, 5002,
                                                                       "127.0.0.1:5003")


def env_entries() -> list[dict[str, Any]]:
    """What ``labgrid-client env`` lists for an acquired demo place."""
    return [
        {"RigBoardNetwork": {"name": "network", "host": "127.0.0.1", "dtls_port": 5000,
                             "command_port": 5001, "telemetry_port": 5002,
                             "bench": "127.0.0.1:5003", "mac": "7C:DF:A1:00:00:01",
                             "hooks": False}},
        {"NetworkSerialPort": {"name": "rom", "host": "127.0.0.1", "port": 4001,
                               "speed": 115200, "protocol": "raw"}},
        {"NetworkSerialPort": {"name": "uart", "host": "127.0.0.1", "port": 4002,
                               "speed": 921600}},
    ]


def test_a_place_resolves_to_rfc2217_and_socket_urls_and_the_board_network() -> None:
    info = board_info("board-1", env_entries())
    assert info.uart == "rfc2217://127.0.0.1:4002?ign_set_control"
    assert info.rom == "socket://127.0.0.1:4001"
    assert (info.host, info.dtls_port, info.telemetry_port) == ("127.0.0.1", 5000, 5002)
    assert info.extra["bench"] == "127.0.0.1:5003"
    assert info.extra["labgrid_place"] == "board-1"


def test_a_place_without_the_rig_resource_or_with_a_bad_one_is_one_clear_error() -> None:
    entries = env_entries()
    with pytest.raises(LabError, match="needs one RigBoardNetwork"):
        board_info("p", entries[1:])
    bad = [{"RigBoardNetwork": {"name": "network", "host": 5}}, *entries[1:]]
    with pytest.raises(LabError, match="resource network"):
        board_info("p", bad)
    with pytest.raises(LabError, match="NoSuchClass"):
        board_info("p", [{"NoSuchClass": {"name": "x"}}, *entries])


class FakeClient(LabClient):
    """labgrid-client's answers: busy for the first ``busy`` tries of each place."""

    def __init__(self, busy: dict[str, int]) -> None:
        super().__init__("127.0.0.1:1", env={})
        self.busy = dict(busy)
        self.calls: list[tuple[str, str]] = []

    def try_acquire(self, place: str) -> str | None:
        self.calls.append(("acquire", place))
        if self.busy.get(place, 0) > 0:
            self.busy[place] -= 1
            return f"Place {place} is already acquired by lab/someone"
        return None

    def release(self, place: str) -> None:
        self.calls.append(("release", place))


class SteppedClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += s


def test_a_held_place_is_waited_for_up_to_the_timeout_never_taken() -> None:
    clock = SteppedClock()
    client = FakeClient({"a": 3})
    lock = PlaceLock(client, "a")
    lock.acquire(wait_s=5.0, poll_s=1.0, sleep=clock.sleep, clock=clock)
    assert lock.held and clock.now == 3.0
    lock.release()
    assert client.calls[-1] == ("release", "a")
    client = FakeClient({"a": 100})
    lock = PlaceLock(client, "a")
    with pytest.raises(PlaceBusy, match="already acquired by lab/someone"):
        lock.acquire(wait_s=5.0, poll_s=1.0, sleep=clock.sleep, clock=clock)
    assert not lock.held and ("release", "a") not in client.calls


class InterruptedClient(FakeClient):
    """Ctrl-C lands while labgrid-client acquires, after the coordinator gave us the place."""

    def try_acquire(self, place: str) -> str | None:
        self.calls.append(("acquire", place))
        raise KeyboardInterrupt

    def acquired_by(self, place: str) -> str | None:
        return self.identity()


def test_ctrl_c_during_acquire_gives_back_a_place_the_coordinator_gave_us() -> None:
    client = InterruptedClient({})
    with pytest.raises(KeyboardInterrupt):
        PlaceLock(client, "a").acquire()
    assert client.calls == [("acquire", "a"), ("release", "a")]


def test_held_places_skip_a_busy_one_and_release_the_rest_on_an_exception() -> None:
    client = FakeClient({"b": 100})
    with pytest.raises(RuntimeError), HeldPlaces(client, ["a", "b", "c"], 0.0, "skip") as held:
        assert [lock.place for lock in held.locks] == ["a", "c"]
        assert "already acquired" in held.skipped["b"]
        raise RuntimeError("the run crashed")
    assert [c for c in client.calls if c[0] == "release"] == [("release", "a"), ("release", "c")]
    client = FakeClient({"b": 100})
    with pytest.raises(PlaceBusy), HeldPlaces(client, ["a", "b"], 0.0, "fail"):
        pass
    # "a" was acquired before "b" refused: it is released, not left behind
    assert ("release", "a") in client.calls


def test_the_report_has_a_section_per_board_and_flags_a_test_that_differs(tmp_path: Path) -> None:
    parts = tmp_path / "parts"
    parts.mkdir()
    for n, (place, outcome) in enumerate([("board-1", "passed"), ("board-2", "failed")]):
        doc = {"worker": f"gw{n}", "target": {"place": place, "mac": f"m{n}"},
               "records": [{"nodeid": "s.py::t_same", "outcome": outcome},
                           {"nodeid": f"s.py::t_{n}", "outcome": "passed"}]}
        (parts / f"part-gw{n}-1.json").write_text(json.dumps(doc))
    (parts / "part-main-1.json").write_text(json.dumps({"worker": "main", "target": {},
                                                        "records": []}))
    boards = load_boards(tmp_path)
    assert [b["place"] for b in boards] == ["board-1", "board-2"]
    assert boards[0]["counts"] == {"passed": 2}
    assert boards[1]["counts"] == {"failed": 1, "passed": 1}
    assert boards[0]["differs"] == boards[1]["differs"] == ["s.py::t_same"]


def test_rig_lab_exporter_config_writes_the_yaml_and_refuses_a_bad_target(
        tmp_path: Path) -> None:
    from click.testing import CliRunner

    from rig.commands.lab import lab
    from rig.errors import UsageError

    out = tmp_path / "exporter.yaml"
    result = CliRunner().invoke(lab, ["exporter-config", "--target", f"board:{SPEC}",
                                      "--place", "bench-7", "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert yaml.safe_load(out.read_text())["bench-7"]["network"]["cls"] == "RigBoardNetwork"
    result = CliRunner().invoke(lab, ["exporter-config", "--target", "emu"])
    assert isinstance(result.exception, UsageError)


def test_rig_bench_takes_several_targets_only_as_labgrid_places() -> None:
    from click.testing import CliRunner

    from rig.commands.bench import bench
    from rig.errors import UserError

    result = CliRunner().invoke(bench, ["--target", "labgrid:a", "--target", "emu"])
    assert isinstance(result.exception, UserError)
    assert "labgrid:PLACE" in str(result.exception)
    result = CliRunner().invoke(bench, ["--target", "emu", "--target", "emu"])
    assert isinstance(result.exception, UserError)
