"""rig.lab without a lab: the exporter YAML, resolving a place's resources through labgrid's
target factory, waiting for / skipping a held place, and the report's per-board section."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, ClassVar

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


# -- labgrid targets on every command (provisioning.labgrid) ----------------------------------

class TaggedClient(FakeClient):
    """A coordinator with places and their tags (what ``labgrid-client -v places`` lists)."""

    PLACES: ClassVar[dict[str, dict[str, str]]] = {
        "bench-1": {"board": "s3"}, "bench-2": {"board": "s3", "rack": "b"},
        "bench-10": {"board": "c3"}, "lab-pc": {},
    }

    def place_tags(self) -> dict[str, dict[str, str]]:
        self.calls.append(("places", ""))
        return self.PLACES


def test_place_patterns_and_tags_expand_to_the_matching_places_in_order() -> None:
    from provisioning.labgrid import expand_places

    client = TaggedClient({})
    assert expand_places(client, ["bench-?"]) == ["bench-1", "bench-2"]
    assert expand_places(client, ["bench-*"]) == ["bench-1", "bench-10", "bench-2"]
    assert expand_places(client, ["tag=board=s3"]) == ["bench-1", "bench-2"]
    assert expand_places(client, ["tag=board=s3,rack=b"]) == ["bench-2"]
    # a name is taken as it is (labgrid refuses an unknown one), each place once
    assert expand_places(client, ["lab-pc", "bench-[12]", "bench-1"]) == [
        "lab-pc", "bench-1", "bench-2"]
    # the coordinator is asked once however many patterns
    assert client.calls.count(("places", "")) == 3 + 1 + 1
    with pytest.raises(LabError, match=r"matches no place.*bench-1, bench-10"):
        expand_places(client, ["rack-*"])
    with pytest.raises(LabError, match="matches no place"):
        expand_places(client, ["tag=board=h2"])
    from rig.errors import UsageError

    with pytest.raises(UsageError, match="KEY=VALUE"):
        expand_places(client, ["tag=board"])


class CannedClient(LabClient):
    """labgrid-client's real output formats (labgrid 26's print_places and Place.show)."""

    def __init__(self, outputs: dict[tuple[str, ...], str]) -> None:
        super().__init__("127.0.0.1:1", env={})
        self.outputs = outputs

    def check(self, *args: str, place: str | None = None) -> str:
        return self.outputs[args]


def test_places_and_their_tags_are_read_from_labgrid_clients_own_output() -> None:
    verbose = ("Place 'bench-1':\n  comment: left rack\n  tags: board=s3, rack=a\n  matches:\n"
               "    bench-host-1/bench-1/*\n  acquired: None\n  acquired resources:\n"
               "  created: 2026-01-01 00:00:00\n  changed: 2026-01-01 00:00:00\n"
               "Place 'bench-2':\n  matches:\n  acquired: host/alice\n  acquired resources:\n")
    client = CannedClient({("places",): f"{'bench-1 (b1)':<40s} left rack\n{'bench-2':<40s} \n",
                           ("-v", "places"): verbose})
    assert client.places() == ["bench-1", "bench-2"]
    assert client.place_tags() == {"bench-1": {"board": "s3", "rack": "a"}, "bench-2": {}}
    assert client.holders() == {"bench-1": None, "bench-2": "host/alice"}


@pytest.mark.parametrize("ending", [None, RuntimeError("crash"), KeyboardInterrupt(),
                                    SystemExit(143)], ids=["ends", "crash", "ctrl-c", "sigterm"])
def test_a_command_holds_its_place_until_it_ends_and_releases_it_on_every_way_out(
        ending: BaseException | None) -> None:
    import click

    from provisioning.labgrid import hold_for_command, lab_options

    client = FakeClient({})
    seen: list[list[tuple[str, str]]] = []

    @click.command()
    @lab_options
    def cmd() -> None:
        _, held = hold_for_command(["a"], client=client)
        assert [lock.place for lock in held.locks] == ["a"]
        seen.append(list(client.calls))  # still held while the command runs
        if ending is not None:
            raise ending

    if ending is None:
        cmd.main([], standalone_mode=False)
    else:
        # click turns Ctrl-C into Abort (the rig's main into one line and status 130)
        raised = click.Abort if isinstance(ending, KeyboardInterrupt) else type(ending)
        with pytest.raises(raised):
            cmd.main([], standalone_mode=False)
    assert seen == [[("acquire", "a")]]
    assert client.calls == [("acquire", "a"), ("release", "a")]


def test_a_one_board_command_refuses_a_pattern_naming_several_before_acquiring_any() -> None:
    from provisioning.labgrid import holding
    from rig.errors import UsageError

    client = TaggedClient({})
    with pytest.raises(UsageError, match=r"names 2 places.*takes one board"), \
            holding(["tag=board=s3"], one=True, client=client):
        pass
    assert not [c for c in client.calls if c[0] == "acquire"]


def test_a_busy_place_is_refused_with_labgrids_words_never_taken() -> None:
    from provisioning.labgrid import LabOptions, holding

    client = FakeClient({"a": 100})
    with pytest.raises(PlaceBusy, match="already acquired by lab/someone"), \
            holding(["a"], LabOptions(wait_s=0.0), client=client):
        pass
    assert client.calls == [("acquire", "a")]


def test_the_labgrid_options_reach_the_place_lookup() -> None:
    import click
    from click.testing import CliRunner

    from provisioning.labgrid import LabOptions, current_options, lab_options

    got: list[LabOptions] = []

    @click.command()
    @lab_options
    def cmd() -> None:
        got.append(current_options())

    result = CliRunner().invoke(cmd, ["--coordinator", "10.0.0.9:20408", "--lg-env", "e.yaml",
                                      "--place-wait", "30"])
    assert result.exit_code == 0, result.output
    assert got == [LabOptions("10.0.0.9:20408", "e.yaml", 30.0)]
    got.clear()
    assert CliRunner().invoke(cmd, []).exit_code == 0
    assert got == [LabOptions(None, None, 0.0)]


def test_provisioning_takes_a_places_rom_port_and_board_network() -> None:
    from provisioning.labgrid import LabError as ProvLabError
    from provisioning.target import place_target

    resources = {
        "network": ("RigBoardNetwork", {"host": "10.0.0.5", "dtls_port": 5000,
                                        "mac": "7C:DF:A1:00:00:01"}),
        "rom": ("NetworkSerialPort", {"host": "10.0.0.2", "port": 4001, "speed": 115200}),
    }
    target = place_target("b", resources)
    # labgrid's NetworkSerialPort default protocol is rfc2217
    assert target.rom == "rfc2217://10.0.0.2:4001?ign_set_control"
    assert (target.host, target.dtls_port, target.mac, target.emulator) == (
        "10.0.0.5", 5000, "7C:DF:A1:00:00:01", False)
    raw = {**resources, "rom": ("NetworkSerialPort", {"host": "h", "port": 1, "protocol": "raw"})}
    assert place_target("b", raw).rom == "socket://h:1"
    with pytest.raises(ProvLabError, match="needs one RigBoardNetwork"):
        place_target("b", {"rom": resources["rom"]})
    with pytest.raises(ProvLabError, match="not a NetworkSerialPort"):
        place_target("b", {**resources, "rom": ("USBSerialPort", {})})


def test_several_credentials_are_matched_to_the_places_by_the_boards_mac(
        tmp_path: Path) -> None:
    from rig.lab.client import credential_for

    files = []
    for n in (1, 2):
        path = tmp_path / f"c{n}.json"
        path.write_text(json.dumps({"identities": [
            {"identity": f"robot-7CDFA100000{n}", "key": "ab" * 16, "role": "robot"}]}))
        files.append(path)
    info = board_info("b", env_entries())  # MAC 7C:DF:A1:00:00:01
    assert credential_for("b", info, (files[1], files[0])) == files[0]
    with pytest.raises(LabError, match="none of the --credentials files holds robot-"):
        credential_for("b", info, (files[1],))


def test_the_demo_rom_line_opens_the_loader_socket_on_use_and_closes_it_on_hang_up() -> None:
    import socket
    import time

    import serial

    from rig.lab.romline import RomLine

    def until(what: str, done: Any) -> Any:
        deadline = time.monotonic() + 30.0
        while not (got := done()):
            assert time.monotonic() < deadline, what
            time.sleep(0.01)
        return got

    with socket.create_server(("127.0.0.1", 0)) as server:
        server.settimeout(30.0)
        line = RomLine("127.0.0.1", server.getsockname()[1]).start()
        try:
            port = serial.Serial(line.path, 115200, timeout=10)
            assert line.sessions == 0  # opening the device alone is no loader session
            port.write(b"\xc0sync\xc0")
            conn, _ = server.accept()
            with conn:
                conn.settimeout(30.0)
                received = b""
                while len(received) < 6:
                    received += conn.recv(64)
                assert received == b"\xc0sync\xc0"
                conn.sendall(b"\xc0reply\xc0")
                assert port.read(7) == b"\xc0reply\xc0"
                port.close()  # the client went away: the loader socket closes (the board boots)
                assert until("the loader socket closed after the hang-up",
                             lambda: conn.recv(64) == b"")
            assert line.sessions == 1
        finally:
            line.stop()


def test_provision_keys_batch_holds_its_labgrid_places_and_uses_their_rom_ports() -> None:
    import click

    from provisioning.target import lab_ports

    class EnvClient(TaggedClient):
        def target_config(self, place: str) -> list[dict[str, Any]]:
            n = place.rpartition("-")[2]
            return [{"RigBoardNetwork": {"name": "network", "host": "10.0.0.5",
                                         "mac": f"7C:DF:A1:00:00:0{n[-1]}"}},
                    {"NetworkSerialPort": {"name": "rom", "host": "10.0.0.2",
                                           "port": 4000 + int(n)}}]

    client = EnvClient({})
    got: list[list[str]] = []

    @click.command()
    def cmd() -> None:
        got.append(lab_ports(["/dev/ttyUSB0", "labgrid:tag=board=s3", "socket://h:1"],
                             client=client))
        assert ("release", "bench-1") not in client.calls  # held while the batch runs

    cmd.main([], standalone_mode=False)
    assert got == [["/dev/ttyUSB0", "rfc2217://10.0.0.2:4001?ign_set_control",
                    "rfc2217://10.0.0.2:4002?ign_set_control", "socket://h:1"]]
    assert [c for c in client.calls if c[0] == "release"] == [("release", "bench-1"),
                                                               ("release", "bench-2")]
    assert lab_ports(["/dev/ttyUSB0"]) == ["/dev/ttyUSB0"]


def test_the_console_drives_a_resolved_place_as_a_board_target() -> None:
    from rig.commands.console import target_factory
    from rig.lab.client import board_spec

    info = board_info("board-1", env_entries())
    factory, name = target_factory(board_spec(info))
    assert name == "board:rfc2217://127.0.0.1:4002?ign_set_control"
    assert callable(factory)
