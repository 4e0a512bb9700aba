"""PSK generation (length, the ``secrets`` source) and the 0600 credentials file."""

from __future__ import annotations

import json
import os
import secrets
import stat
from pathlib import Path

import pytest

from provisioning import keys
from provisioning.credentials import (
    CredentialEntry,
    Credentials,
    StagedCredentials,
    load_credentials,
    parse_credentials,
    write_credentials,
)
from provisioning.errors import CredentialsFileError, KeyLengthError


@pytest.mark.req("PROV-PSK")
def test_default_key_is_32_random_bytes() -> None:
    key = keys.generate_psk()
    assert len(key) == 32 == keys.DEFAULT_KEY_BYTES
    assert keys.generate_psk() != key  # 2^-256 chance of a false failure


@pytest.mark.req("PROV-PSK")
@pytest.mark.parametrize("n", [16, 17, 24, 32, 64])
def test_key_lengths_from_16_to_64_are_honoured(n: int) -> None:
    assert len(keys.generate_psk(n)) == n


@pytest.mark.req("PROV-PSK")
@pytest.mark.parametrize("n", [0, 1, 8, 15])
def test_keys_shorter_than_16_bytes_are_refused(n: int) -> None:
    with pytest.raises(KeyLengthError, match=f"--key-bytes {n} is too short: .* at least 16"):
        keys.generate_psk(n)


def test_keys_longer_than_the_firmware_stores_are_refused() -> None:
    with pytest.raises(KeyLengthError, match="at most 64"):
        keys.generate_psk(65)


@pytest.mark.req("PROV-PSK")
def test_the_default_random_source_is_secrets_token_bytes(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []

    def spy(n: int) -> bytes:
        calls.append(n)
        return b"\x5a" * n

    # The default is bound at definition time, so patching secrets proves nothing; check
    # the binding itself, then that a call really goes through the given source.
    assert keys.generate_psk.__defaults__ is not None
    assert keys.generate_psk.__defaults__[1] is secrets.token_bytes
    assert keys.generate_psk(20, spy) == b"\x5a" * 20
    assert calls == [20]


def test_a_short_random_source_is_caught() -> None:
    with pytest.raises(KeyLengthError, match="returned 3 bytes instead of 16"):
        keys.generate_psk(16, lambda n: b"abc")


# -- credentials file -------------------------------------------------------------

ROBOT_KEY = bytes(range(32))
OP_KEY = bytes(range(100, 116))


def _creds() -> Credentials:
    return Credentials(
        identities=(
            CredentialEntry("robot-AABBCCDDEEFE", ROBOT_KEY, "robot"),
            CredentialEntry("op-alice", OP_KEY, "operator"),
        ),
        host="192.168.4.1",
        dtls_port=5684,
        mac="AA:BB:CC:DD:EE:FE",
    )


def test_credentials_file_follows_the_contract_and_is_0600(tmp_path: Path) -> None:
    path = write_credentials(tmp_path / "robot.json", _creds())
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    doc = json.loads(path.read_text())
    assert doc["identities"] == [
        {"identity": "robot-AABBCCDDEEFE", "key": ROBOT_KEY.hex(), "role": "robot"},
        {"identity": "op-alice", "key": OP_KEY.hex(), "role": "operator"},
    ]
    assert doc["host"] == "192.168.4.1" and doc["dtls_port"] == 5684
    loaded = load_credentials(path)
    assert loaded.psk_store() == {"robot-AABBCCDDEEFE": ROBOT_KEY, "op-alice": OP_KEY}
    assert loaded.robot is not None and loaded.robot.identity == "robot-AABBCCDDEEFE"
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_credentials_file_is_0600_even_with_a_permissive_umask(tmp_path: Path) -> None:
    old = os.umask(0)
    try:
        path = write_credentials(tmp_path / "c.json", _creds())
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def test_existing_credentials_file_is_refused_without_force(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    path.write_text("precious")
    with pytest.raises(
        CredentialsFileError, match="already exists: choose another name or add --force"
    ):
        write_credentials(path, _creds())
    assert path.read_text() == "precious"
    write_credentials(path, _creds(), force=True)
    assert load_credentials(path).robot is not None
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def test_file_appearing_between_staging_and_commit_is_not_overwritten(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    staged = StagedCredentials(path, _creds(), force=False)
    path.write_text("someone else's")
    with pytest.raises(CredentialsFileError, match="appeared while provisioning"):
        staged.commit()
    assert path.read_text() == "someone else's"


def test_discarded_staging_leaves_nothing(tmp_path: Path) -> None:
    staged = StagedCredentials(tmp_path / "c.json", _creds(), force=False)
    assert len(list(tmp_path.iterdir())) == 1
    staged.discard()
    assert list(tmp_path.iterdir()) == []


def test_missing_folder_and_directory_target_are_refused(tmp_path: Path) -> None:
    with pytest.raises(CredentialsFileError, match="does not exist: create it first"):
        write_credentials(tmp_path / "nope" / "c.json", _creds())
    with pytest.raises(CredentialsFileError, match="is a directory"):
        write_credentials(tmp_path, _creds())


def test_reprs_never_show_keys() -> None:
    text = repr(_creds())
    assert ROBOT_KEY.hex() not in text and OP_KEY.hex() not in text
    assert "robot-AABBCCDDEEFE" in text


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ([], "no 'identities' list"),
        ({"identities": [1]}, "not an object"),
        ({"identities": [{"key": "00", "role": "robot"}]}, "no identity string"),
        ({"identities": [{"identity": "x", "key": "00", "role": "admin"}]}, "role must be"),
        ({"identities": [{"identity": "x", "key": "zz", "role": "robot"}]}, "no hex key"),
    ],
)
def test_malformed_credentials_are_rejected(doc: object, message: str) -> None:
    with pytest.raises(CredentialsFileError, match=message):
        parse_credentials(doc)
