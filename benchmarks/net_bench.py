"""Network figures of the emulated robot, printed (not a test): DTLS handshake time of the rig's
client next to `openssl s_client`, command-to-motor-output latency over DTLS and plaintext on
the real clock, and how many DTLS sessions the board holds at once.

Run: .venv/bin/python benchmarks/net_bench.py [--samples N]. It provisions a throw-away
emulator with the real provision-keys; it knows the rig's public API only.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from firmware_ref.net import control_proto as cp
from rig.emulator.bench_api import BenchClient
from rig.links.dtls_client import Credential, DtlsControlClient, load_credentials
from rig.net_bench import (
    OPENSSL_CIPHERS,
    Latency,
    dtls_request_latency,
    openssl_handshake_s,
    openssl_session,
    plaintext_request_latency,
    rig_handshake_s,
    sessions_held,
)
from rig.target import SpawnedEmulator

BIN = Path(sys.executable).parent
# A command must change the drive this much to count as "reached the motor pins".
SPEEDS = (0.2, 0.3)


def _wait_drive_change(bench: BenchClient, before: float, t0: float, timeout_s: float) -> float:
    while True:
        drive = bench.call("motors")["drive"][0]
        now = time.perf_counter()
        if abs(drive - before) > 1e-6:
            return now - t0
        if now - t0 > timeout_s:
            state = bench.call("status")["safety"]
            raise RuntimeError(f"a velocity command never reached the motor outputs: {state}")


def motor_latency_dtls(client: DtlsControlClient, bench: BenchClient, samples: int) -> Latency:
    """Send (encrypt + datagram) to the first changed drive at the pins, probed via the bench
    API (its ~0.1-0.3 ms round trip is included: an upper bound)."""
    times: list[float] = []
    for n in range(samples):
        before = bench.call("motors")["drive"][0]
        seq = client.next_seq()
        t0 = time.perf_counter()
        client.send_raw(cp.encode(cp.Velocity(seq, SPEEDS[n % 2], 0.0, 0.0)))
        times.append(_wait_drive_change(bench, before, t0, 2.0))
        client.wait_reply(seq)
    return Latency.of(times)


def motor_latency_plaintext(host: str, port: int, bench: BenchClient, samples: int) -> Latency:
    times: list[float] = []
    base = int(time.time() * 1000) & 0x3FFF_FFFF  # the plaintext port keeps a replay window
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.connect((host, port))
        sock.settimeout(2.0)
        for n in range(samples):
            before = bench.call("motors")["drive"][0]
            t0 = time.perf_counter()
            sock.send(cp.encode(cp.Velocity(base + n, SPEEDS[n % 2], 0.0, 0.0)))
            times.append(_wait_drive_change(bench, before, t0, 2.0))
            sock.recv(65536)
        # a plaintext peer holds authority like any other: hand it on for the next one
        sock.send(cp.encode(cp.Release(base + samples)))
        sock.recv(65536)
    return Latency.of(times)


def _server_handshake_us(bench: BenchClient, local_port: int | None = None) -> int:
    """The server's own handshake time of the newest established session (or the one from
    ``local_port``): cookie-bearing ClientHello to Finished, the same yardstick for any peer."""
    sessions = [s for s in bench.call("dtls_sessions")["sessions"] if s["established"]]
    if local_port is not None:
        sessions = [s for s in sessions if s["address"].endswith(f":{local_port}")]
    if not sessions:
        raise RuntimeError("no established DTLS session to time")
    return int(sessions[-1]["handshake_us"])


def server_side_handshakes(
    bench: BenchClient, port: int, credential: Credential, cipher: str, runs: int
) -> tuple[float, float]:
    """Median server-side handshake (ms) for the rig client and for openssl s_client."""
    rig_us: list[int] = []
    ossl_us: list[int] = []
    for _ in range(runs):
        client = DtlsControlClient("127.0.0.1", port, credential, ciphers=(cipher,))
        try:
            client.connect()
            rig_us.append(_server_handshake_us(bench, client.local_address[1]))
        finally:
            client.close()
        with openssl_session("127.0.0.1", port, credential, cipher):
            ossl_us.append(_server_handshake_us(bench))
    rig_us.sort()
    ossl_us.sort()
    return rig_us[len(rig_us) // 2] / 1000, ossl_us[len(ossl_us) // 2] / 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--handshakes", type=int, default=10)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="net-bench-") as tmp:
        sdk = Path(tmp) / "sdkconfig"
        sdk.write_text("CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y\n")
        emu = SpawnedEmulator.start(
            Path(tmp) / "board", clock="real",
            extra_args=["--sdkconfig", str(sdk)], stderr=subprocess.DEVNULL,
        )
        try:
            info = emu.info
            creds_path = Path(tmp) / "creds.json"
            assert info.rom is not None
            subprocess.run(
                [str(BIN / "provision-keys"), "--port", info.rom, "--credentials-out",
                 str(creds_path), "--host", "127.0.0.1", "--dtls-port", str(info.dtls_port),
                 "--quiet"],  # no allow-list: a plaintext peer may claim authority too
                check=True, capture_output=True, timeout=120,
            )
            bench = emu.bench()
            deadline = time.monotonic() + 10
            while not bench.call("hello")["provisioned"]:
                if time.monotonic() > deadline:
                    raise SystemExit("the emulator did not reboot provisioned")
                time.sleep(0.05)
            time.sleep(0.3)  # relay self-test at boot
            creds = load_credentials(creds_path)
            robot = creds.choose(role="robot")
            print(f"emulator {info.mac} (real clock, plaintext control on), "
                  f"{args.samples} samples per latency figure")
            for cipher in OPENSSL_CIPHERS:
                rig_s = rig_handshake_s("127.0.0.1", info.dtls_port, robot, cipher,
                                        runs=args.handshakes)
                ossl_s = openssl_handshake_s("127.0.0.1", info.dtls_port, robot, cipher,
                                             runs=max(3, args.handshakes // 2))
                ratio = rig_s / ossl_s if ossl_s > 0 else float("inf")
                print(f"handshake {cipher} client-side: rig {rig_s * 1000:.2f} ms, openssl "
                      f"s_client {ossl_s * 1000:.2f} ms (process start-up subtracted), ratio "
                      f"rig/openssl {ratio:.2f}")
                rig_srv, ossl_srv = server_side_handshakes(
                    bench, info.dtls_port, robot, cipher, max(3, args.handshakes // 2)
                )
                print(f"handshake {cipher} server-side: rig {rig_srv:.2f} ms, openssl "
                      f"{ossl_srv:.2f} ms, ratio rig/openssl {rig_srv / ossl_srv:.2f}")
            client = DtlsControlClient("127.0.0.1", info.dtls_port, robot, timeout_s=5.0)
            client.connect()
            try:
                rtt = dtls_request_latency(client, args.samples)
                motor = motor_latency_dtls(client, bench, args.samples)
                client.release()  # hand authority on, so the plaintext peer can claim it
            finally:
                client.close()
            print(f"DTLS request->reply round trip: {rtt.describe()}")
            print(f"DTLS command->motor output:     {motor.describe()}")
            probe = Latency.of([_probe_s(bench) for _ in range(args.samples)])
            plain_motor = motor_latency_plaintext(
                "127.0.0.1", info.command_port, bench, args.samples
            )
            plain_rtt = plaintext_request_latency("127.0.0.1", info.command_port, args.samples)
            print(f"plaintext request->reply:       {plain_rtt.describe()}")
            print(f"plaintext command->motor:       {plain_motor.describe()}")
            print(f"(bench API probe round trip, included above: {probe.describe()})")
            held = sessions_held("127.0.0.1", info.dtls_port, robot, attempts=8)
            print(f"DTLS sessions held at once: {held} (of 8 attempted)")
        finally:
            emu.close()


def _probe_s(bench: BenchClient) -> float:
    t0 = time.perf_counter()
    bench.call("motors")
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
