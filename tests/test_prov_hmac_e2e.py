"""The HMAC scheme end to end, every tool a real process: ``provision-keys --encrypt --scheme
hmac`` burns an HMAC_UP key into the emulated board's eFuses with espefuse over the ROM port
and writes the encrypted store; the board boots with the keys its HMAC peripheral derives
and ``openssl s_client`` handshakes with the credentials; the real ``esptool read-flash`` of
the NVS holds no key byte; the real ``espefuse`` shows the block read-protected (zeros);
``inspect`` decrypts only with the key file; ``--rotate`` works; the ledger says ``hmac``;
and a board whose eFuse key this host lost is refused, untouched."""

from __future__ import annotations

import json
import stat
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from firmware_ref.nvs.sec_provider import keys_from_hmac
from provisioning.credentials import load_credentials
from provisioning.encryption import hmac_nvs_keys, read_hmac_key
from rig.links.dtls_client import Credential
from rig.net_bench import OPENSSL_CIPHERS, NetBenchError, openssl_session
from rig.sim.efuse import Efuses
from rig.target import SpawnedEmulator

pytestmark = [pytest.mark.slow, pytest.mark.req("PROV-PSK")]

BIN = Path(sys.executable).parent
PROVISION = [sys.executable, "-c", "from provisioning.cli import main; main()"]
CIPHER = next(iter(OPENSSL_CIPHERS))


@pytest.fixture(scope="module")
def board(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SpawnedEmulator]:
    emu = SpawnedEmulator.start(tmp_path_factory.mktemp("hmac-board"), clock="stepped",
                                timeout_s=120, stderr=subprocess.DEVNULL)
    try:
        yield emu
    finally:
        emu.close()


def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*args], capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def windows(secret: bytes, n: int = 8) -> list[bytes]:
    return [secret[i : i + n] for i in range(len(secret) - n + 1)]


def handshake_all(emu: SpawnedEmulator, creds_path: Path) -> None:
    """Every identity of the file handshakes, retried until the board has booted on them
    (it boots by itself once the ROM session ends; generous: a loaded runner is slow)."""
    for entry in load_credentials(creds_path).identities:
        cred = Credential(entry.identity, entry.key, entry.role)
        deadline = time.monotonic() + 60
        while True:
            try:
                with openssl_session("127.0.0.1", emu.info.dtls_port, cred, CIPHER) as elapsed:
                    assert elapsed > 0
                break
            except NetBenchError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)


def test_hmac_scheme_end_to_end(tmp_path: Path, board: SpawnedEmulator) -> None:
    rom = str(board.info.rom)
    creds = tmp_path / "robot.json"
    ledger = tmp_path / "L.jsonl"
    # --verbose: espefuse's own messages are shown too, and must not carry the key either
    out = run(*PROVISION, "--port", rom, "--encrypt", "--scheme", "hmac", "--operator", "alice",
              "--credentials-out", str(creds), "--ledger", str(ledger), "--verbose")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "BLOCK_KEY0" in out.stdout and "HMAC scheme" in out.stdout
    key = read_hmac_key(tmp_path / "robot-hmac-key.bin")
    derived = hmac_nvs_keys(key)
    first = load_credentials(creds)
    secrets = [e.key for e in first.identities] + [key, derived.eky, derived.tky]
    handshake_all(board, creds)

    # the real esptool: the NVS partition is ciphertext, no key byte in it
    dump = tmp_path / "nvs.bin"
    got = run(str(BIN / "esptool"), "--chip", "esp32s3", "--port", rom, "--before",
              "no-reset", "--after", "no-reset", "read-flash", "0x9000", "0x6000", str(dump))
    assert got.returncode == 0, got.stdout + got.stderr
    nvs = dump.read_bytes()
    assert nvs != b"\xff" * len(nvs) and b"op-alice" not in nvs and b"robot-" not in nvs
    for secret in secrets:
        assert not any(w in nvs for w in windows(secret))
    # the real espefuse: BLOCK_KEY0 is HMAC_UP, read- and write-protected, reads zeros
    summary = run(str(BIN / "espefuse"), "--chip", "esp32s3", "--port", rom, "--before",
                  "no-reset", "summary")
    assert summary.returncode == 0, summary.stdout + summary.stderr
    text = summary.stdout
    assert "= HMAC_UP R/-" in text.split("KEY_PURPOSE_0", 1)[1].splitlines()[0]
    assert "-/-" in text.split("BLOCK_KEY0 (BLOCK4)", 1)[1].split("BLOCK_KEY1", 1)[0]
    dumped = run(str(BIN / "espefuse"), "--chip", "esp32s3", "--port", rom, "--before",
                 "no-reset", "dump")
    line = next(ln for ln in dumped.stdout.splitlines() if ln.startswith("BLOCK_KEY0"))
    assert line.split("dump:")[1].split() == ["00000000"] * 8
    assert "esptool: BURN BLOCK4" in out.stdout + out.stderr  # espefuse's messages shown
    for secret in secrets:
        shown = (text + dumped.stdout + out.stdout + out.stderr).lower()
        assert secret.hex() not in shown
        # nor as the little-endian register words espefuse writes
        assert not any(f"{w:08x}" in shown for (w,) in struct.iter_unpack("<I", secret))

    # the burned bits persist in the emulator's state directory (0600), as the chip's do
    fuses = board.state_dir / "efuse.json"
    assert stat.S_IMODE(fuses.stat().st_mode) == 0o600
    assert keys_from_hmac(Efuses(fuses), 0) == derived

    # inspect: nothing without the key, everything (redacted) with it
    blind = run(*PROVISION, "inspect", rom, "--json")
    assert blind.returncode == 0 and json.loads(blind.stdout)["encrypted"] is True
    seen = run(*PROVISION, "inspect", rom, "--json", "--hmac-key-file",
               str(tmp_path / "robot-hmac-key.bin"))
    assert seen.returncode == 0, seen.stderr
    doc = json.loads(seen.stdout)
    assert doc["security"]["dtls_id"]["value"] == first.identities[0].identity
    assert doc["security"]["dtls_psk"]["redacted"] is True

    # --rotate: a new robot key, the board's eFuse key kept (nothing burned again)
    rot = run(*PROVISION, "--port", rom, "--encrypt", "--scheme", "hmac", "--rotate",
              "--credentials-out", str(creds), "--force", "--ledger", str(ledger))
    assert rot.returncode == 0, rot.stdout + rot.stderr
    assert "burning" not in rot.stdout + rot.stderr
    second = load_credentials(creds)
    assert second.identities[0].key != first.identities[0].key
    assert second.identities[1:] == first.identities[1:]
    handshake_all(board, creds)

    records = [json.loads(x) for x in ledger.read_text().splitlines()]
    assert [r["action"] for r in records] == ["provision", "rotate"]
    assert all(r["encrypted"] and r["scheme"] == "hmac" for r in records)
    for secret in secrets:
        assert secret.hex() not in ledger.read_text()
    verify = run(*PROVISION, "ledger", "verify", str(ledger))
    assert verify.returncode == 0, verify.stdout + verify.stderr

    # the host copy lost: the board's eFuse key cannot be replaced, so it is refused
    (tmp_path / "robot-hmac-key.bin").unlink()
    lost = run(*PROVISION, "--port", rom, "--encrypt", "--scheme", "hmac", "--credentials-out",
               str(tmp_path / "again.json"))
    assert lost.returncode == 1
    assert "already holds an HMAC_UP key" in lost.stderr and "untouched" in lost.stderr
    assert not (tmp_path / "again.json").exists()
    handshake_all(board, creds)  # still on its keys
