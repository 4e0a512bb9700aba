"""Wall time of ``provision-keys`` against a bare ``esptool write-flash`` of the same image.

Both run as fresh processes against one ``rig rom-server`` (same emulated board, same
transport), so the ratio is what provisioning's extra work costs: reading the MAC, the
partition table and the NVS pages in use, building and checking the image, writing it in
power-cut-safe order and verifying it. Both verify by the loader's MD5 (esptool after
write-flash, provision-keys by default); ``--verify readback`` times provision-keys reading
the whole partition back as well. Every provision-keys run after the first re-provisions a
board that already holds an NVS store, so its pages in use are read each time. Prints the
median of ``--runs`` runs of each and their ratio (goal: at most 1.3).

    .venv/bin/python benchmarks/provision_vs_esptool.py [--runs 5] [--no-stub]
        [--verify md5|readback]
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MAC = "AA:BB:CC:DD:EE:FE"
PROVISION = [sys.executable, "-c", "from provisioning.cli import main; main()"]
SETTINGS = ["--operator", "alice", "--operator", "bob", "--wifi-ssid", "Bench",
            "--wifi-password-file", "PWFILE", "--speed-limit", "0.8"]  # fmt: skip


def timed(argv: list[str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"benchmark step failed: {' '.join(argv[:4])} ...\n{proc.stderr}")
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="runs of each (median taken)")
    parser.add_argument("--no-stub", action="store_true", help="both tools on the ROM loader only")
    parser.add_argument("--verify", choices=("md5", "readback"), default="md5",
                        help="provision-keys' verify mode (esptool always checks the MD5)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        (work / "pw").write_text("bench passphrase\n")
        settings = [s if s != "PWFILE" else str(work / "pw") for s in SETTINGS]
        server = subprocess.Popen(
            [sys.executable, "-m", "rig", "rom-server", "--flash", str(work / "flash.bin"),
             "--mac", MAC],
            stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            assert server.stdout is not None
            url = json.loads(server.stdout.readline())["rom"]
            image = work / "nvs.bin"
            subprocess.run(
                [*PROVISION, "--dry-run", "--mac", MAC, "--image-out", str(image), *settings],
                check=True, capture_output=True, timeout=120,
            )  # fmt: skip
            stub = ["--no-stub"] if args.no_stub else []
            provision = [*PROVISION, "--port", url, *settings, *stub, "-q",
                         "--verify", args.verify,
                         "--credentials-out", str(work / "c.json"), "--force"]  # fmt: skip
            esptool = [sys.executable, "-m", "esptool", "--chip", "esp32s3", "--port", url,
                       "--before", "no-reset", "--after", "no-reset", *stub,
                       "write-flash", "0x9000", str(image)]  # fmt: skip
            prov_s: list[float] = []
            esp_s: list[float] = []
            for _ in range(args.runs):
                # Interleaved, so drift in machine load hits both alike.
                esp_s.append(timed(esptool))
                prov_s.append(timed(provision))
        finally:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=20)

    p, e = statistics.median(prov_s), statistics.median(esp_s)
    mode = "ROM loader only" if args.no_stub else "esptool stub"
    print(f"rig rom-server, {mode}, 0x6000-byte NVS image, --verify {args.verify}, "
          f"median of {args.runs} runs")
    print(f"  esptool write-flash   {e:7.3f} s   (runs: {', '.join(f'{x:.3f}' for x in esp_s)})")
    print(f"  provision-keys        {p:7.3f} s   (runs: {', '.join(f'{x:.3f}' for x in prov_s)})")
    print(f"  ratio provision-keys / esptool write-flash = {p / e:.2f} (goal <= 1.3)")


if __name__ == "__main__":
    main()
