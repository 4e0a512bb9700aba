"""The encrypted-NVS demo as a test: three emulated boards with flash encryption, provisioned
by one ``provision-keys batch --encrypt --ledger L``; ``openssl s_client`` handshakes with
each board's credentials; the real ``esptool read-flash`` of each NVS and nvs_keys partition
holds none of the key bytes; the ledger has three encrypted records, no secret, and
``ledger verify`` passes, then fails after one byte is changed."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from provisioning.credentials import load_credentials
from provisioning.encryption import read_keys_file
from rig.links.dtls_client import Credential
from rig.net_bench import OPENSSL_CIPHERS, openssl_session
from rig.target import SpawnedEmulator

pytestmark = [pytest.mark.slow, pytest.mark.req("PROV-PSK")]

BIN = Path(sys.executable).parent
PROVISION = [sys.executable, "-c", "from provisioning.cli import main; main()"]
CIPHER = next(iter(OPENSSL_CIPHERS))
NVS = (0x9000, 0x6000)
KEYS = (0x110000, 0x1000)


@pytest.fixture
def boards(tmp_path: Path) -> Iterator[list[SpawnedEmulator]]:
    emus: list[SpawnedEmulator] = []
    try:
        for n in range(3):
            emus.append(SpawnedEmulator.start(
                tmp_path / f"board{n}", clock="stepped", extra_args=["--flash-encryption"],
                timeout_s=120, stderr=subprocess.DEVNULL,
            ))  # fmt: skip
        yield emus
    finally:
        for emu in emus:
            emu.close()


def read_flash(rom: str, spans: list[tuple[int, int]], out: Path) -> list[bytes]:
    """The real esptool's read-flash of each span, one esptool run per span."""
    got = []
    for n, (start, size) in enumerate(spans):
        run = subprocess.run(
            [str(BIN / "esptool"), "--chip", "esp32s3", "--port", rom, "--before", "no-reset",
             "--after", "no-reset", "read-flash", hex(start), hex(size), f"{out}.{n}"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert run.returncode == 0, run.stdout + run.stderr
        got.append(Path(f"{out}.{n}").read_bytes())
    return got


def windows(secret: bytes, n: int = 8) -> list[bytes]:
    return [secret[i : i + n] for i in range(len(secret) - n + 1)]


def wait_provisioned(emu: SpawnedEmulator) -> None:
    deadline = time.monotonic() + 60  # generous: a loaded runner is slow, never wrong
    while not emu.actions.hello()["provisioned"] and time.monotonic() < deadline:
        time.sleep(0.1)
    assert emu.actions.hello()["provisioned"]


def test_three_encrypted_boards_in_one_batch(tmp_path: Path, boards: list[SpawnedEmulator]
                                             ) -> None:
    ledger = tmp_path / "L.jsonl"
    creds_dir = tmp_path / "creds"
    ports = [p for emu in boards for p in ("--port", str(emu.info.rom))]
    t0 = time.perf_counter()
    run = subprocess.run(
        [*PROVISION, "batch", *ports, "--encrypt", "--operator", "alice", "--ledger",
         str(ledger), "--credentials-dir", str(creds_dir), "--quiet"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    batch_s = time.perf_counter() - t0
    assert run.returncode == 0, run.stdout + run.stderr
    print(f"\nbatch --encrypt of 3 boards: {batch_s:.1f} s")

    secrets: list[bytes] = []
    per_board: list[tuple[str, list[bytes]]] = []
    for emu in boards:
        identity = "robot-" + emu.info.mac.replace(":", "")
        creds = load_credentials(creds_dir / f"{identity}.json")
        nvs_keys = read_keys_file(creds_dir / f"{identity}-nvs-keys.bin")
        board_secrets = [e.key for e in creds.identities] + [nvs_keys.eky, nvs_keys.tky]
        secrets += board_secrets
        per_board.append((identity, board_secrets))
        wait_provisioned(emu)
        # openssl s_client handshakes with the robot's and the operator's credentials
        for entry in creds.identities:
            cred = Credential(entry.identity, entry.key, entry.role)
            with openssl_session("127.0.0.1", emu.info.dtls_port, cred, CIPHER) as elapsed:
                assert elapsed > 0
    # the real esptool's read of the NVS and nvs_keys partitions (the boards at once):
    # ciphertext only
    with ThreadPoolExecutor(len(boards)) as pool:
        dumps = list(pool.map(
            lambda b: read_flash(str(b.info.rom), [NVS, KEYS], tmp_path / b.info.mac[-2:]),
            boards,
        ))  # fmt: skip
    for (identity, board_secrets), (nvs, keys) in zip(per_board, dumps, strict=True):
        for data in (nvs, keys):
            assert data != b"\xff" * len(data)
            for secret in board_secrets:
                assert not any(w in data for w in windows(secret))
        assert b"op-alice" not in nvs and identity.encode() not in nvs

    # nothing secret in the batch's output or the ledger
    ledger_text = ledger.read_text()
    for text in (run.stdout + run.stderr, ledger_text):
        for secret in secrets:
            assert secret.hex() not in text and secret.hex().upper() not in text
    records = [json.loads(line) for line in ledger_text.splitlines()]
    assert len(records) == 3 and all(r["encrypted"] is True for r in records)
    assert {r["mac"] for r in records} == {emu.info.mac for emu in boards}

    verify = subprocess.run([*PROVISION, "ledger", "verify", str(ledger)],
                            capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    raw = bytearray(ledger.read_bytes())
    at = raw.index(b'"speed_lim_mm_s":null') + len(b'"speed_lim_mm_s":nul')
    raw[at] = ord("L")  # one byte of the second field of record 1
    ledger.write_bytes(bytes(raw))
    broken = subprocess.run([*PROVISION, "ledger", "verify", str(ledger)],
                            capture_output=True, text=True, timeout=60)
    assert broken.returncode == 1
    assert "line 1" in broken.stdout + broken.stderr
