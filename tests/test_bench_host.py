"""The bench host's op set and refusals (rig/bench_host), on the simulated bench, over TCP."""

from __future__ import annotations

import json

import pytest

from rig.bench_host.ops import REFUSED_FAULTS, REFUSED_OPS
from rig.bench_host.server import BenchHost
from rig.emulator.bench_api import BenchApiError, BenchClient, Dispatcher, encode_request
from rig.faultboard import FaultBoard
from rig.sim.bench_board import SimBenchBoard
from rig.sim.runner import SimRunner

# the contract of docs/bench-host.md
SERVED = ["duty", "estop", "fault", "fault_clear", "hello", "instruments", "load", "outputs",
          "power", "power_cycle", "release_all", "senses", "supply"]


@pytest.fixture
def host() -> BenchHost:
    runner = SimRunner(button_bounce=False)
    bench = SimBenchBoard(runner.board)
    runner.boot()
    runner.run_for_ms(300)
    return BenchHost(FaultBoard(bench.smbus()))


def call(host: BenchHost, op: str, **args: object) -> dict[str, object]:
    reply: dict[str, object] = json.loads(
        Dispatcher(host.ops.handlers()).handle_line(encode_request(1, op, args)))
    return reply


def test_op_set_is_the_documented_one(host: BenchHost) -> None:
    hello = call(host, "hello")["result"]
    assert isinstance(hello, dict)
    assert hello["ops"] == SERVED
    assert hello["clock"] == "real" and hello["fault_kinds"] == ["relay", "nfault", "current"]
    assert set(hello["refused_ops"]) == set(REFUSED_OPS)


@pytest.mark.parametrize("op", sorted(REFUSED_OPS))
def test_every_op_a_bench_lacks_is_refused_naming_the_capability(host: BenchHost, op: str) -> None:
    reply = call(host, op)
    assert reply["ok"] is False
    assert f"lacks the capability {REFUSED_OPS[op][0]!r}" in str(reply["error"])


@pytest.mark.parametrize("kind", sorted(REFUSED_FAULTS))
def test_faults_a_bench_cannot_make_are_refused(host: BenchHost, kind: str) -> None:
    reply = call(host, "fault", kind=kind, ms=100)
    assert reply["ok"] is False and REFUSED_FAULTS[kind][0] in str(reply["error"])
    assert call(host, "fault_clear", kind=kind)["ok"] is True


def test_bench_ops_drive_the_board_and_bad_args_are_clear(host: BenchHost) -> None:
    assert call(host, "estop", action="press")["result"] == {"button_pressed": True,
                                                             "loop_open": True}
    assert call(host, "outputs")["result"]["estop_loop_open"] is True  # type: ignore[index]
    assert "release" in str(call(host, "estop", action="hold")["error"])
    assert "in ms, not control cycles" in str(
        call(host, "fault", kind="nfault", driver="front", cycles=3)["error"])
    assert "fixed load steps" in str(
        call(host, "fault", kind="current", start_a=0, end_a=6, ms=100)["error"])
    loaded = call(host, "load", step="thermal_warning")["result"]
    assert isinstance(loaded, dict) and loaded["load"] == "thermal_warning"
    released = call(host, "release_all")["result"]
    assert isinstance(released, dict) and released["latches"] == [0, 0]


def test_served_over_tcp(host: BenchHost) -> None:
    host.start()
    try:
        assert host.ready()["ops"] == SERVED
        with BenchClient(host.address, timeout_s=10) as client:
            assert client.call("senses")["estop_loop_closed"] is True
            with pytest.raises(BenchApiError, match="stepped_clock"):
                client.call("advance", ms=10)
    finally:
        host.stop()


def test_rig_bench_host_without_a_bus_is_a_one_line_error() -> None:
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "rig", "bench-host", "--i2c", "i2c-250"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        "error: cannot open /dev/i2c-250: No such file or directory (is the I2C interface "
        "enabled and the user in the i2c group?)"]


def test_duty_op_measures_the_motors_and_instruments_carry_it() -> None:
    runner = SimRunner(button_bounce=False)
    bench = SimBenchBoard(runner.board)
    runner.boot()
    runner.run_for_ms(300)
    host = BenchHost(FaultBoard(bench.smbus(), sleep=lambda s: runner.run_for_us(
        max(1, round(s * 1e6))), monotonic=lambda: runner.clock.now_us() / 1e6))
    hello = call(host, "hello")["result"]
    assert isinstance(hello, dict) and "duty_meter" in hello["capabilities"]
    runner.firmware.cmd_vel_callback("test", -0.4, 0.0, 0.0)
    runner.run_for_ms(50)
    reply = call(host, "duty")["result"]
    assert isinstance(reply, dict)
    truth = runner.board.motor_output(0).drive
    assert truth < -0.2 and reply["duty"]["fl"] == pytest.approx(truth, abs=reply["resolution"])
    both = call(host, "instruments")["result"]
    assert isinstance(both, dict) and set(both["duty"]["duty"]) == {"fl", "fr", "rl", "rr"}
    # without the ADCs: no duty meter, and the op says what is missing
    bare = BenchHost(FaultBoard(SimBenchBoard(SimRunner().board).smbus(), duty_addresses=None))
    hello = call(bare, "hello")["result"]
    assert isinstance(hello, dict) and "duty_meter" not in hello["capabilities"]
    assert "no duty ADCs" in str(call(bare, "duty")["error"])


def test_a_bench_without_senses_offers_no_instruments() -> None:
    runner = SimRunner()
    bench = SimBenchBoard(runner.board)
    host = BenchHost(FaultBoard(bench.smbus(), sense_address=None))
    hello = call(host, "hello")["result"]
    assert isinstance(hello, dict) and "instruments" not in hello["capabilities"]
    assert "no sense inputs" in str(call(host, "senses")["error"])
