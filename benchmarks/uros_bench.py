"""Benchmark of the micro-ROS UART link on the emulator: /cmd_vel-to-motor latency against
wire time, sustained telemetry throughput against link capacity, recovery after an agent restart.

Runs the emulated board (real clock, pty paced at the baud rate) in this process and the rig's
SerialAgent on its pty; reads motor outputs as ground truth. Prints figures; asserts nothing.

    .venv/bin/python benchmarks/uros_bench.py [--samples 200] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from firmware_ref.uros.node import UrosConfig
from firmware_ref.xrce.types import TWIST
from rig.emulator.api_ops import make_handlers
from rig.emulator.board import EmulatedBoard, EmulatorOptions, PortPlan
from rig.emulator.uros_service import UrosService
from rig.uros.agent import BITS_PER_BYTE_8N1, SerialAgent


def start_board(state_dir: Path, config: UrosConfig | None = None) -> EmulatedBoard:
    options = EmulatorOptions(state_dir, clock="real", ports=PortPlan.from_base(0))
    board = EmulatedBoard(options, services=[UrosService(config)])
    board.start(make_handlers(board))
    return board


def motor_duties(board: EmulatedBoard) -> tuple[float, ...]:
    with board.lock:
        return tuple(board.sim.motor_drive_duties())


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def cmd_vel_latency(board: EmulatedBoard, samples: int) -> dict[str, Any]:
    """Alternate two speeds; time from the agent's write() to the new duty at the pins."""
    latencies_ms: list[float] = []
    frame_bytes: list[int] = []
    with SerialAgent(board.ready()["uart"]) as agent:
        agent.wait_for_graph()
        agent.publish("/cmd_vel", {"linear": {"x": 0.2}})
        agent.run_for(0.2)
        speeds = (0.3, 0.2)
        for i in range(samples):
            before = motor_duties(board)
            bytes_before = agent.agent.stats.bytes_out
            data = TWIST.encode({"linear": {"x": speeds[i % 2]}})
            t0 = time.perf_counter()
            delivered = agent.agent.publish("rt/cmd_vel", data, agent.clock())
            agent._send()
            if not delivered:
                agent.run_for(0.02)
                continue
            frame_bytes.append(agent.agent.stats.bytes_out - bytes_before)
            while motor_duties(board) == before:
                if time.perf_counter() - t0 > 1.0:
                    break
                time.sleep(0.0001)  # leave the board lock to the board thread
            else:
                latencies_ms.append((time.perf_counter() - t0) * 1000)
            agent.run_for(0.03)  # acks and telemetry, and a pause well under the timeout
    baud = board.uart.baud if board.uart is not None else 921600
    wire_ms = statistics.median(frame_bytes) * BITS_PER_BYTE_8N1 / baud * 1000
    return {
        "samples": len(latencies_ms),
        "p50_ms": round(percentile(latencies_ms, 0.5), 3),
        "p99_ms": round(percentile(latencies_ms, 0.99), 3),
        "max_ms": round(max(latencies_ms), 3),
        "frame_bytes": statistics.median(frame_bytes),
        "wire_time_ms": round(wire_ms, 3),
    }


def telemetry_throughput(board: EmulatedBoard, duration_s: float) -> dict[str, Any]:
    with SerialAgent(board.ready()["uart"]) as agent:
        agent.wait_for_graph()
        agent.stats.samples_in.clear()
        bytes0 = agent.agent.framing_stats.bytes_in
        t0 = time.monotonic()
        agent.run_for(duration_s)
        elapsed = time.monotonic() - t0
        moved = agent.agent.framing_stats.bytes_in - bytes0
        rates = {k: round(v / elapsed, 1) for k, v in sorted(agent.stats.samples_in.items())}
        crc = agent.agent.framing_stats.crc_errors
    capacity = agent.baud / BITS_PER_BYTE_8N1
    return {
        "bytes_per_s": round(moved / elapsed),
        "link_fraction": round(moved / elapsed / capacity, 4),
        "samples_per_s": rates,
        "crc_errors": crc,
    }


def agent_restart_recovery(board: EmulatedBoard, rounds: int) -> dict[str, Any]:
    """Close the agent, leave the node alone for 0.5 s, start a new one: time until /cmd_vel
    has a reader again (session, all 23 entities, READ_DATA)."""
    uart = board.ready()["uart"]
    times_ms: list[float] = []
    for _ in range(rounds):
        with SerialAgent(uart) as agent:
            agent.wait_for_graph()
        time.sleep(0.5)
        t0 = time.monotonic()
        with SerialAgent(uart) as agent:
            data = TWIST.encode({})

            def reader_back(agent: SerialAgent = agent, data: bytes = data) -> bool:
                got = agent.agent.publish("rt/cmd_vel", data, agent.clock()) > 0
                agent._send()
                return got

            if agent.run_until(reader_back, 10.0):
                times_ms.append((time.monotonic() - t0) * 1000)
    return {
        "rounds": len(times_ms),
        "p50_ms": round(statistics.median(times_ms), 1),
        "max_ms": round(max(times_ms), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--duration", type=float, default=5.0)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        board = start_board(Path(tmp) / "a")
        try:
            figures["cmd_vel_latency"] = cmd_vel_latency(board, args.samples)
            figures["telemetry_default_rates"] = telemetry_throughput(board, args.duration)
            figures["agent_restart_recovery"] = agent_restart_recovery(board, args.rounds)
        finally:
            board.stop()
        # the link's ceiling: IMU asked for 500 Hz (165 kB/s of samples into a 92 kB/s wire)
        board = start_board(Path(tmp) / "b", UrosConfig(poll_period_us=2_000, imu_period_us=2_000))
        try:
            figures["telemetry_saturated"] = telemetry_throughput(board, args.duration)
        finally:
            board.stop()
    if args.json:
        print(json.dumps(figures))
        return
    lat = figures["cmd_vel_latency"]
    print(
        f"/cmd_vel -> motor output over the UART ({lat['samples']} samples): "
        f"p50 {lat['p50_ms']} ms, p99 {lat['p99_ms']} ms, max {lat['max_ms']} ms; "
        f"wire time of the {lat['frame_bytes']}-byte frame at 921600 baud: "
        f"{lat['wire_time_ms']} ms"
    )
    for key in ("telemetry_default_rates", "telemetry_saturated"):
        t = figures[key]
        print(
            f"{key}: {t['bytes_per_s']} B/s = {t['link_fraction'] * 100:.1f} % of the link; "
            f"samples/s {t['samples_per_s']}; CRC errors {t['crc_errors']}"
        )
    rec = figures["agent_restart_recovery"]
    print(
        f"agent restart -> /cmd_vel reader back ({rec['rounds']} rounds): "
        f"p50 {rec['p50_ms']} ms, max {rec['max_ms']} ms"
    )


if __name__ == "__main__":
    main()
