"""The rig DTLS client's credentials file handling and its failure messages."""

from __future__ import annotations

import json
import os
import socket
import threading
from pathlib import Path

import pytest
from net_fakes import OPERATOR_ID, ROBOT_ID, FakeTarget, make_store

from firmware_ref.net.stack import NetStack
from rig.emulator.clocks import MonotonicClock
from rig.emulator.net_host import NetHost
from rig.errors import UserError
from rig.links import control_codec as cp
from rig.links.dtls_client import (
    Credential,
    CredentialsError,
    DtlsControlClient,
    DtlsTimeout,
    load_credentials,
    parse_credentials,
)


def credentials_json(store: dict[str, bytes], **extra: object) -> str:
    return json.dumps(
        {
            "identities": [
                {"identity": ROBOT_ID, "key": store[ROBOT_ID].hex(), "role": "robot"},
                {"identity": OPERATOR_ID, "key": store[OPERATOR_ID].hex(), "role": "operator"},
            ],
            **extra,
        }
    )


def test_parse_and_choose() -> None:
    store = make_store()
    creds = parse_credentials(credentials_json(store, host="127.0.0.1", dtls_port=5684))
    assert creds.host == "127.0.0.1" and creds.dtls_port == 5684
    assert creds.choose().identity == OPERATOR_ID  # an operator first
    assert creds.choose(role="robot").identity == ROBOT_ID
    assert creds.choose(identity=ROBOT_ID).key == store[ROBOT_ID]
    with pytest.raises(CredentialsError, match="not in the credentials file"):
        creds.choose(identity="nobody")


def test_keys_never_show_in_reprs_or_errors() -> None:
    store = make_store()
    creds = parse_credentials(credentials_json(store))
    text = repr(creds) + repr(creds.choose())
    for key in store.values():
        assert key.hex() not in text
    bad = json.dumps({"identities": [{"identity": "x", "key": "ab" * 8 + "zz", "role": "robot"}]})
    with pytest.raises(CredentialsError) as info:
        parse_credentials(bad)
    assert "abab" not in str(info.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{", "not JSON"),
        ("[]", "no 'identities'"),
        ('{"identities": []}', "no identities"),
        ('{"identities": [1]}', "not an object"),
        ('{"identities": [{"key": "00", "role": "robot"}]}', "no identity"),
        ('{"identities": [{"identity": "a", "key": "00", "role": "admin"}]}', "role"),
        ('{"identities": [{"identity": "a", "role": "robot"}]}', "no key"),
        ('{"identities": [{"identity": "a", "key": "0g", "role": "robot"}]}', "not hex"),
        ('{"identities": [{"identity": "a", "key": "00", "role": "robot"}]}', "at least 16"),
    ],
)
def test_bad_credentials_files_say_what_is_wrong(text: str, message: str) -> None:
    with pytest.raises(CredentialsError, match=message) as info:
        parse_credentials(text)
    assert isinstance(info.value, UserError)


def test_bad_host_and_port_fields() -> None:
    store = make_store()
    with pytest.raises(CredentialsError, match="dtls_port"):
        parse_credentials(credentials_json(store, dtls_port=70000))
    with pytest.raises(CredentialsError, match="host"):
        parse_credentials(credentials_json(store, host=5))


def test_load_credentials_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CredentialsError, match="cannot read"):
        load_credentials(tmp_path / "absent.json")


def test_from_credentials_file_connects(tmp_path: Path) -> None:
    store = make_store()
    stack = NetStack(MonotonicClock(), FakeTarget(), store)
    with NetHost(stack, lock=threading.RLock()) as host:
        path = tmp_path / "creds.json"
        path.write_text(credentials_json(store, host="127.0.0.1", dtls_port=host.dtls_port))
        with DtlsControlClient.from_credentials(load_credentials(path), role="robot") as client:
            assert client.identity == ROBOT_ID
            assert client.ping(3).result is cp.ResultCode.ACCEPTED
            assert client.handshake_s is not None and client.handshake_s > 0
        assert host.error is None


def test_handshake_timeout_when_nothing_answers() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))  # bound but never answers
        port = silent.getsockname()[1]
        client = DtlsControlClient(
            "127.0.0.1", port, Credential(ROBOT_ID, os.urandom(16)), timeout_s=0.3
        )
        try:
            with pytest.raises(DtlsTimeout, match="timed out"):
                client.connect()
        finally:
            client.close()


def test_pump_keeps_a_watching_session_alive() -> None:
    store = make_store()
    stack = NetStack(MonotonicClock(), FakeTarget(), store)
    with NetHost(stack, lock=threading.RLock()) as host:
        client = DtlsControlClient(
            "127.0.0.1", host.dtls_port, Credential(OPERATOR_ID, store[OPERATOR_ID])
        )
        with client:
            client.pump(0.35, keepalive_s=0.1)
            assert client.counters.sent >= 3  # pings, since the client sent nothing itself
            assert client.counters.telemetry >= 2
            assert client.ping(1).result is cp.ResultCode.ACCEPTED
