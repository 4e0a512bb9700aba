"""Wall time of ``provision-keys batch --encrypt`` for 1 and for N boards, and of one board's
``provision-keys --encrypt`` against a bare ``esptool write-flash`` of the same image.

Every board is a fresh ``rig emulate --flash-encryption`` (stepped clock), so each batch run
is a first provisioning: the table gains ``nvs_keys``, the keys go through the chip's flash
encryption, the NVS is written in the power-cut-safe order and read back. The single-board
comparison runs both tools as fresh processes against one already encrypted board
(``provision-keys --encrypt`` then keeps the board's keys and writes the NVS only), the same
image size, interleaved, median of ``--runs``.

    .venv/bin/python benchmarks/provision_encrypted_batch.py [--boards 4] [--runs 3]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rig.target import SpawnedEmulator

PROVISION = [sys.executable, "-c", "from provisioning.cli import main; main()"]
ESPTOOL = str(Path(sys.executable).parent / "esptool")


def timed(argv: list[str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"benchmark step failed: {' '.join(argv[3:6])} ...\n{proc.stdout}"
                         f"{proc.stderr}")
    return elapsed


def boards(work: Path, n: int, tag: str) -> list[SpawnedEmulator]:
    return [
        SpawnedEmulator.start(work / f"{tag}{i}", clock="stepped",
                              extra_args=["--flash-encryption"], timeout_s=120,
                              stderr=subprocess.DEVNULL)
        for i in range(n)
    ]


def batch_seconds(work: Path, n: int, tag: str) -> float:
    emus = boards(work, n, tag)
    try:
        ports = [a for e in emus for a in ("--port", str(e.info.rom))]
        return timed([*PROVISION, "batch", *ports, "--encrypt", "--operator", "alice",
                      "--ledger", str(work / f"{tag}.jsonl"), "--credentials-dir",
                      str(work / f"{tag}-creds"), "--quiet"])
    finally:
        for e in emus:
            e.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--boards", type=int, default=4, help="boards in the larger batch")
    parser.add_argument("--runs", type=int, default=3, help="runs of each (median taken)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        one = [batch_seconds(work, 1, f"one{r}-") for r in range(args.runs)]
        many = [batch_seconds(work, args.boards, f"many{r}-") for r in range(args.runs)]
        print(f"batch --encrypt, 1 board: median {statistics.median(one):.2f} s "
              f"({', '.join(f'{t:.2f}' for t in one)})")
        print(f"batch --encrypt, {args.boards} boards: median {statistics.median(many):.2f} s "
              f"({', '.join(f'{t:.2f}' for t in many)})")

        (emu,) = boards(work, 1, "single")
        try:
            rom = str(emu.info.rom)
            creds = work / "single.json"
            prov = [*PROVISION, "--port", rom, "--encrypt", "--operator", "alice",
                    "--credentials-out", str(creds), "--force"]
            timed(prov)  # first run: table, keys; later runs write the NVS only
            image = work / "nvs.bin"
            timed([ESPTOOL, "--chip", "esp32s3", "--port", rom, "--before", "no-reset",
                   "--after", "no-reset", "read-flash", "0x9000", "0x6000", str(image)])
            bare = [ESPTOOL, "--chip", "esp32s3", "--port", rom, "--before", "no-reset",
                    "--after", "no-reset", "write-flash", "0x9000", str(image)]
            p_times, e_times = [], []
            for _ in range(args.runs):
                p_times.append(timed(prov))
                e_times.append(timed(bare))
        finally:
            emu.close()
        p, e = statistics.median(p_times), statistics.median(e_times)
        print(f"one board: provision-keys --encrypt {p:.2f} s, esptool write-flash of the "
              f"same 0x6000-byte image {e:.2f} s, ratio {p / e:.1f}")


if __name__ == "__main__":
    main()
