"""Benchmark of the companion's rosbridge channel on the emulator: a rosbridge client's
publish of /cmd_vel -> new duty at the motor pins (p50/p99, against the UART wire time of the
sample plus one 10 ms control period), and samples/s a rosbridge subscriber receives per topic
against the samples/s the board published to the agent over the same interval.

Runs the emulated board (real clock, pty paced at the baud rate) and the companion in this
process; the client is a plain WebSocket speaking rosbridge JSON, as a browser does. Prints
figures; asserts nothing.

    .venv/bin/python benchmarks/rosbridge_bench.py [--samples 100] [--duration 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from websockets.sync.client import ClientConnection, connect

from rig.companion.emulated import CompanionService
from rig.emulator.api_ops import make_handlers
from rig.emulator.board import EmulatedBoard, EmulatorOptions, PortPlan
from rig.emulator.uros_service import UrosService
from rig.uros.agent import BITS_PER_BYTE_8N1

CONTROL_PERIOD_MS = 10.0
TOPICS = ("/ultrasonic/front", "/imu/data", "/odom", "/emergency_stop_state", "/safety_state")


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def motor_duties(board: EmulatedBoard) -> tuple[float, ...]:
    with board.lock:
        return tuple(board.sim.motor_drive_duties())


def wait_graph(ws: ClientConnection) -> None:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        ws.send(json.dumps({"op": "call_service", "id": "t", "service": "/rosapi/topics"}))
        reply = json.loads(ws.recv(timeout=10))
        if "/cmd_vel" in reply.get("values", {}).get("topics", []):
            return
        time.sleep(0.2)
    raise SystemExit("the board's graph never reached the companion")


def cmd_vel_latency(board: EmulatedBoard, companion: CompanionService, url: str,
                    samples: int) -> dict[str, Any]:
    assert companion.thread is not None
    agent = companion.thread.background
    latencies: list[float] = []
    wire_bytes: list[int] = []
    with connect(url, proxy=None) as ws:
        wait_graph(ws)
        speeds = (0.3, 0.2)
        for i in range(samples):
            before = motor_duties(board)
            out_before = int(agent.link_stats()["bytes_out"])
            t0 = time.perf_counter()
            ws.send(json.dumps({"op": "publish", "topic": "/cmd_vel",
                                "msg": {"linear": {"x": speeds[i % 2]}}}))
            while motor_duties(board) == before:
                if time.perf_counter() - t0 > 1.0:
                    break
                time.sleep(0.0001)
            else:
                latencies.append((time.perf_counter() - t0) * 1000)
                wire_bytes.append(int(agent.link_stats()["bytes_out"]) - out_before)
            time.sleep(0.03)
    baud = board.uart.baud if board.uart is not None else 921600
    wire_ms = statistics.median(wire_bytes) * BITS_PER_BYTE_8N1 / baud * 1000
    return {
        "samples": len(latencies),
        "p50_ms": round(percentile(latencies, 0.5), 3),
        "p99_ms": round(percentile(latencies, 0.99), 3),
        "uart_bytes_per_sample": statistics.median(wire_bytes),
        "wire_time_ms": round(wire_ms, 3),
        "wire_plus_control_period_ms": round(wire_ms + CONTROL_PERIOD_MS, 3),
    }


def subscriber_rates(companion: CompanionService, url: str, duration_s: float) -> dict[str, Any]:
    assert companion.thread is not None
    agent = companion.thread.background
    counts = dict.fromkeys(TOPICS, 0)
    with connect(url, proxy=None, max_size=None) as ws:
        wait_graph(ws)
        for topic in TOPICS:
            ws.send(json.dumps({"op": "subscribe", "topic": topic}))
        time.sleep(0.5)  # the first samples of each are in flight
        # drop what queued meanwhile: until a 50 ms gap, or 1 s at most (with 50 Hz topics
        # subscribed a gap may never come: an unbounded drain hung the benchmark)
        drain_until = time.monotonic() + 1.0
        while time.monotonic() < drain_until:
            try:
                ws.recv(timeout=0.05)
            except TimeoutError:
                break
        before = dict(agent.link_stats()["samples_in"])
        t0 = time.monotonic()
        while time.monotonic() - t0 < duration_s:
            try:
                msg = json.loads(ws.recv(timeout=0.1))
            except TimeoutError:
                continue
            if msg.get("op") == "publish" and msg.get("topic") in counts:
                counts[msg["topic"]] += 1
        elapsed = time.monotonic() - t0
        after = dict(agent.link_stats()["samples_in"])
    rows = {}
    for topic in TOPICS:
        dds = "rt" + topic
        board_rate = (after.get(dds, 0) - before.get(dds, 0)) / elapsed
        rows[topic] = {"received_per_s": round(counts[topic] / elapsed, 1),
                       "board_per_s": round(board_rate, 1)}
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        companion = CompanionService(port=0)
        options = EmulatorOptions(Path(tmp), clock="real", ports=PortPlan.from_base(0))
        board = EmulatedBoard(options, services=[UrosService(), companion])
        board.start(make_handlers(board))
        try:
            url = board.ready()["rosbridge"]
            figures = {"cmd_vel_latency": cmd_vel_latency(board, companion, url, args.samples),
                       "subscriber_rates": subscriber_rates(companion, url, args.duration)}
        finally:
            board.stop()
    lat = figures["cmd_vel_latency"]
    print(f"rosbridge /cmd_vel publish -> motor duty: p50 {lat['p50_ms']} ms, p99 "
          f"{lat['p99_ms']} ms ({lat['samples']} samples); UART wire time "
          f"{lat['wire_time_ms']} ms + one control period = "
          f"{lat['wire_plus_control_period_ms']} ms")
    for topic, row in figures["subscriber_rates"].items():
        print(f"{topic}: subscriber {row['received_per_s']}/s, board {row['board_per_s']}/s")
    if args.json:
        print(json.dumps(figures))


if __name__ == "__main__":
    main()
