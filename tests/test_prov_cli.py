"""provision-keys offline: --dry-run, inspect's JSON contract, redaction, one-line errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from provisioning.cli import main
from provisioning.credentials import load_credentials

MAC = "AA:BB:CC:DD:EE:FE"
PASSWORD = "correct horse battery"


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    try:
        main(list(argv))
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def dry(tmp_path: Path, *extra: str) -> list[str]:
    return ["--dry-run", "--mac", MAC, "--image-out", str(tmp_path / "nvs.bin"), *extra]


# -- dry run --------------------------------------------------------------------------


@pytest.mark.req("PROV-PSK")
@pytest.mark.req("PROV-OPS")
@pytest.mark.req("PROV-WIFI")
def test_dry_run_then_inspect_shows_every_value_as_given(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "ops.txt").write_text("# night shift\ncarol\n")
    code, out, err = run(
        capsys,
        *dry(tmp_path, "--operator", "alice", "--operator", "bob",
             "--operators-file", str(tmp_path / "ops.txt"),
             "--wifi-ssid", "Lab 5G", "--wifi-password", PASSWORD, "--speed-limit", "0.75",
             "--key-bytes", "24", "--credentials-out", str(tmp_path / "c.json"),
             "--host", "10.1.2.3"),
    )  # fmt: skip
    assert code == 0, err
    assert "no port touched" in out
    # the summary names the file it wrote, and does not also say nothing was exported
    assert f"credentials: {tmp_path / 'c.json'} (mode 0600)" in out
    assert "not exported" not in out
    creds = load_credentials(tmp_path / "c.json")
    keys = creds.psk_store()
    assert set(keys) == {"robot-AABBCCDDEEFE", "op-alice", "op-bob", "op-carol"}
    assert all(len(k) == 24 for k in keys.values())
    for key in keys.values():
        assert key.hex() not in out + err
    assert PASSWORD not in out + err

    code, out, _ = run(capsys, "inspect", str(tmp_path / "nvs.bin"), "--json", "--show-secrets")
    assert code == 0
    doc = json.loads(out)
    assert doc["security"].pop("commit")["value"].startswith("v1:")  # docs/nvs-layout.md
    assert doc["security"] == {
        "dtls_id": {"type": "string", "value": "robot-AABBCCDDEEFE"},
        "dtls_psk": {"type": "blob", "value": keys["robot-AABBCCDDEEFE"].hex()},
    }
    assert doc["wifi"] == {
        "ssid": {"type": "string", "value": "Lab 5G"},
        "password": {"type": "string", "value": PASSWORD},
    }
    assert doc["safety"] == {"speed_lim": {"type": "u32", "value": 750}}
    ops = doc["operators"]
    assert ops["count"] == {"type": "u8", "value": 3}
    assert [ops[f"id{n}"]["value"] for n in range(3)] == ["op-alice", "op-bob", "op-carol"]
    assert ops["key2"]["value"] == keys["op-carol"].hex()
    assert ops["allowlist"]["value"] == "op-alice\nop-bob\nop-carol"


def test_inspect_redacts_secrets_by_default(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    creds = str(tmp_path / "c.json")
    args = dry(tmp_path, "--operator", "alice", "--wifi-ssid", "Lab",
               "--wifi-password", PASSWORD, "--credentials-out", creds)  # fmt: skip
    assert run(capsys, *args)[0] == 0
    keys = load_credentials(tmp_path / "c.json").psk_store()
    for extra in ([], ["--json"]):
        code, out, _ = run(capsys, "inspect", str(tmp_path / "nvs.bin"), *extra)
        assert code == 0
        assert PASSWORD not in out
        for key in keys.values():
            assert key.hex() not in out
        assert "robot-AABBCCDDEEFE" in out and "op-alice" in out
    doc = json.loads(out)
    assert doc["security"]["dtls_psk"] == {
        "type": "blob", "value": None, "redacted": True, "length": 32,
    }  # fmt: skip
    assert doc["wifi"]["password"] == {"type": "string", "value": None, "redacted": True}
    assert doc["operators"]["key0"]["redacted"] is True
    assert doc["wifi"]["ssid"]["value"] == "Lab"


def test_image_and_credentials_are_not_overwritten_without_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run(capsys, *dry(tmp_path))[0] == 0
    first = (tmp_path / "nvs.bin").read_bytes()
    code, _, err = run(capsys, *dry(tmp_path))
    assert code == 1 and "already exists: choose another name or add --force" in err
    assert (tmp_path / "nvs.bin").read_bytes() == first
    assert run(capsys, *dry(tmp_path, "--force"))[0] == 0
    assert (tmp_path / "nvs.bin").read_bytes() != first  # a new key


# -- password sources -----------------------------------------------------------------


def _password_in_image(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> str:
    code, out, _ = run(capsys, "inspect", str(tmp_path / "nvs.bin"), "--json", "--show-secrets")
    assert code == 0
    return str(json.loads(out)["wifi"]["password"]["value"])


def test_password_from_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "pw").write_text(PASSWORD + "\n")
    args = dry(tmp_path, "--wifi-ssid", "Lab", "--wifi-password-file", str(tmp_path / "pw"))
    code, out, err = run(capsys, *args)
    assert code == 0, err
    assert PASSWORD not in out + err
    assert _password_in_image(tmp_path, capsys) == PASSWORD


def test_password_from_the_environment(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PROVISION_KEYS_WIFI_PASSWORD", PASSWORD)
    code, _, err = run(capsys, *dry(tmp_path, "--wifi-ssid", "Lab"))
    assert code == 0, err
    assert _password_in_image(tmp_path, capsys) == PASSWORD


def test_password_from_stdin(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", "from provisioning.cli import main; main()",
         *dry(tmp_path, "--wifi-ssid", "Lab", "--wifi-password-file", "-")],
        input=PASSWORD + "\n", capture_output=True, text=True, timeout=60,
        env={**os.environ, "PROVISION_KEYS_WIFI_PASSWORD": ""},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert PASSWORD not in proc.stdout + proc.stderr
    inspect = subprocess.run(
        [sys.executable, "-c", "from provisioning.cli import main; main()",
         "inspect", str(tmp_path / "nvs.bin"), "--json", "--show-secrets"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert json.loads(inspect.stdout)["wifi"]["password"]["value"] == PASSWORD


def test_two_password_sources_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "pw").write_text(PASSWORD)
    args = dry(tmp_path, "--wifi-ssid", "Lab", "--wifi-password", PASSWORD,
               "--wifi-password-file", str(tmp_path / "pw"))  # fmt: skip
    code, _, err = run(capsys, *args)
    assert code == 2 and "give the Wi-Fi password once" in err


def test_ssid_without_password_off_a_terminal_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("PROVISION_KEYS_WIFI_PASSWORD", raising=False)
    code, _, err = run(capsys, *dry(tmp_path, "--wifi-ssid", "Lab"))
    assert code == 2 and "without a password" in err
    assert not (tmp_path / "nvs.bin").exists()


# -- errors -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "code", "message"),
    [
        ([], 2, "give --port PORT"),
        (["--bogus"], 2, "No such option '--bogus'"),
        (["--dry-run"], 2, "--dry-run needs --mac MAC (or --target with a MAC)"),
        (["--port", "socket://127.0.0.1:1", "--dry-run", "--mac", MAC, "--image-out", "x"],
         2, "--dry-run touches no port"),
        (["--port", "socket://127.0.0.1:1", "--mac", MAC], 2, "belong to --dry-run"),
        (["--dry-run", "--mac", "AA:BB", "--image-out", "x"], 2, "is not 6 hex bytes"),
        (["--dry-run", "--mac", MAC, "--image-out", "x", "--key-bytes", "15"], 2, "too short"),
        (["--dry-run", "--mac", MAC, "--image-out", "x", "--speed-limit", "1.3"], 2, "hard cap"),
        (["--dry-run", "--mac", MAC, "--image-out", "x", "--operator", "Eve!"], 2, "not allowed"),
        (["--dry-run", "--mac", MAC, "--image-out", "x", "--rotate"], 2, "--rotate needs"),
        (["--dry-run", "--mac", MAC, "--image-out", "x", "--nvs-size", "0x2000"], 1, "at least"),
        (["--dry-run", "--mac", MAC, "--image-out", "x", "--wifi-ssid", "Lab",
          "--wifi-password", "short"], 2, "a WPA2 passphrase has 8 to 63"),
        (["inspect", "/no/such/file"], 1, "neither a file nor a port"),
    ],
)  # fmt: skip
def test_bad_command_lines_give_one_line_and_a_status(
    argv: list[str], code: int, message: str, capsys: pytest.CaptureFixture[str],
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    monkeypatch.chdir(tmp_path)
    got, _, err = run(capsys, *argv)
    assert got == code
    assert message in err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert "Traceback" not in err and not (tmp_path / "x").exists()


def test_unreachable_port_is_an_untouched_one_line_error(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code, _, err = run(capsys, "--port", f"socket://127.0.0.1:{port}", "-q")
    assert code == 1
    assert "cannot connect to an ESP32-S3 ROM loader" in err
    assert err.rstrip().endswith("(board untouched: nothing was written)")
    assert err.count("\n") == 1


def test_inspect_rejects_a_file_that_is_not_nvs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "odd.bin").write_bytes(b"\x00" * 100)
    code, _, err = run(capsys, "inspect", str(tmp_path / "odd.bin"))
    assert code == 1 and "whole number of 4096-byte pages" in err


def test_inspect_of_a_blank_image_is_empty(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "blank.bin").write_bytes(b"\xff" * 0x6000)
    code, out, _ = run(capsys, "inspect", str(tmp_path / "blank.bin"), "--json")
    assert code == 0 and json.loads(out) == {}


def test_help_lists_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "--help")
    assert code == 0
    options = ("--port", "--baud", "--wifi-ssid", "--wifi-password", "--wifi-password-file",
               "--operator", "--operators-file", "--speed-limit", "--rotate", "--key-bytes",
               "--credentials-out", "--force", "--dry-run", "--mac", "--image-out")  # fmt: skip
    for option in options:
        assert option in out


def test_an_unexpected_bug_is_one_line_without_its_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import provisioning.flow

    def buggy(*args: object) -> bytes:
        raise RuntimeError(f"bug while holding {PASSWORD}")

    monkeypatch.setattr(provisioning.flow, "build_image", buggy)
    code, out, err = run(capsys, *dry(tmp_path, "--wifi-ssid", "Lab", "--wifi-password", PASSWORD))
    assert code == 1
    assert "internal error RuntimeError at" in err and err.count("\n") == 1
    assert PASSWORD not in out + err and "Traceback" not in err


def test_the_prompt_hides_the_password_and_asks_twice(monkeypatch: pytest.MonkeyPatch) -> None:
    import click

    from provisioning.cli import resolve_password

    monkeypatch.delenv("PROVISION_KEYS_WIFI_PASSWORD", raising=False)
    seen: dict[str, object] = {}

    def fake_prompt(text: str, **kw: object) -> str:
        seen.update(kw)
        return PASSWORD

    monkeypatch.setattr(click, "prompt", fake_prompt)
    assert resolve_password("Lab", None, None, interactive=True) == PASSWORD
    assert seen["hide_input"] is True and seen["confirmation_prompt"] is True
    assert resolve_password(None, None, None, interactive=True) is None  # no SSID: no prompt


def test_the_password_variable_alone_does_not_ask_for_wifi(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PROVISION_KEYS_WIFI_PASSWORD", PASSWORD)
    assert run(capsys, *dry(tmp_path))[0] == 0
    code, out, _ = run(capsys, "inspect", str(tmp_path / "nvs.bin"), "--json")
    assert code == 0 and "wifi" not in json.loads(out)
