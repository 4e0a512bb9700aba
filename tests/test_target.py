import json
from pathlib import Path

import pytest

from rig.target import AttachedEmulator, ReadyInfo, TargetError, parse_board_spec

READY = {
    "mac": "AA:BB:CC:DD:EE:FF", "uart": "/dev/pts/7", "rom": "socket://127.0.0.1:4000",
    "dtls_port": 5684, "command_port": 8888, "telemetry_port": 9999,
    "control": "127.0.0.1:4001", "portal": "127.0.0.1:4002",
}


def test_ready_line_round_trips_and_keeps_extra_keys() -> None:
    info = ReadyInfo.parse(json.dumps(READY))
    assert info.dtls_port == 5684 and info.control == "127.0.0.1:4001"
    assert info.extra == {"portal": "127.0.0.1:4002"}
    assert ReadyInfo.parse(info.to_json()) == info


@pytest.mark.parametrize(("line", "message"), [
    ("not json", "not JSON"), ("[1]", "not a JSON object"), ('{"mac": "x"}', "lacks uart"),
])
def test_bad_ready_lines_are_clear_errors(line: str, message: str) -> None:
    with pytest.raises(TargetError, match=message):
        ReadyInfo.parse(line)


def test_attach_reads_the_last_json_line(tmp_path: Path) -> None:
    f = tmp_path / "ready"
    f.write_text("booting...\n" + json.dumps(READY) + "\n")
    assert AttachedEmulator.from_file(f).info.mac == "AA:BB:CC:DD:EE:FF"
    with pytest.raises(TargetError, match="cannot read"):
        AttachedEmulator.from_file(tmp_path / "missing")


def test_board_spec() -> None:
    info = parse_board_spec("uart=/dev/ttyUSB0,host=10.0.0.5,rom=/dev/ttyUSB1,faults=i2c-1")
    assert (info.uart, info.host, info.rom, info.control) == (
        "/dev/ttyUSB0", "10.0.0.5", "/dev/ttyUSB1", None)
    assert info.extra == {"faults": "i2c-1"}
    with pytest.raises(TargetError, match="needs host"):
        parse_board_spec("uart=/dev/ttyUSB0")
    with pytest.raises(TargetError, match="unknown keys"):
        parse_board_spec("uart=/dev/ttyUSB0,host=h,colour=red")
