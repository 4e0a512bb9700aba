import threading
import time

import serial

from rig.emulator.uart import PtyUart


def test_bytes_cross_the_pty_both_ways_in_raw_mode() -> None:
    got: list[bytes] = []
    arrived = threading.Event()

    def on_rx(data: bytes) -> None:
        got.append(data)
        if b"".join(got).endswith(b"\x7e\x0d"):
            arrived.set()

    uart = PtyUart(on_rx, baud=921600)
    uart.start()
    try:
        with serial.Serial(uart.path, 921600, timeout=2) as host:
            host.write(b"\x00\x11\x13\x7e\x0d")  # XON/XOFF and CR must pass untouched
            assert arrived.wait(2)
            uart.write(b"\x03\x1a\x7e\n\r")
            assert host.read(5) == b"\x03\x1a\x7e\n\r"
        assert b"".join(got) == b"\x00\x11\x13\x7e\x0d"
    finally:
        uart.stop()


def test_pacing_costs_the_wire_time() -> None:
    uart = PtyUart(lambda data: None, baud=115200)
    uart.start()
    try:
        with serial.Serial(uart.path, 115200, timeout=3) as host:
            payload = bytes(range(256)) * 8  # 2048 bytes = 177.8 ms at 115200 8N1
            start = time.monotonic()
            uart.write(payload)
            assert host.read(len(payload)) == payload
            elapsed = time.monotonic() - start
        assert elapsed >= 0.9 * len(payload) * 10 / 115200
    finally:
        uart.stop()


def test_bit_errors_are_injected_and_counted() -> None:
    uart = PtyUart(lambda data: None, baud=921600, seed=1)
    uart.set_faults(bit_error_rate=0.01)
    uart.start()
    try:
        with serial.Serial(uart.path, 921600, timeout=2) as host:
            uart.write(b"\x00" * 1000)
            data = host.read(1000)
        flipped = sum(bin(b).count("1") for b in data)
        assert flipped == uart.counters.bits_flipped > 0
    finally:
        uart.stop()


def test_sustained_output_keeps_up_with_the_baud_rate() -> None:
    # 46 kB at 921600 8N1 is 0.5 s of wire time; the pacer must not lose time to late wake-ups
    # (a loose bound: a loaded machine may be slower to read, never faster than the wire).
    # A UART has no back-pressure: a reader starved by a busy host loses bytes, which the UART
    # counts; such an attempt says nothing about the pacer and is repeated (at most 3 times).
    payload = bytes(range(256)) * 180
    wire_s = len(payload) * 10 / 921600
    starved = 0
    for _attempt in range(3):
        uart = PtyUart(lambda data: None, baud=921600)
        uart.start()
        try:
            with serial.Serial(uart.path, 921600, timeout=5) as host:
                start = time.monotonic()
                uart.write(payload)
                got = host.read(len(payload))
                elapsed = time.monotonic() - start
            lost = uart.counters.bytes_discarded_no_reader
        finally:
            uart.stop()
        if lost:
            starved += 1
            continue
        same = got == payload  # compared here: pytest's diff of 46 kB would take minutes
        assert same, f"{len(got)} of {len(payload)} bytes, none counted lost: corrupted"
        assert elapsed >= 0.95 * wire_s, f"{elapsed:.3f} s: faster than the wire ({wire_s:.3f} s)"
        return
    raise AssertionError(f"the reader was starved in all {starved} attempts (bytes lost each time)")
