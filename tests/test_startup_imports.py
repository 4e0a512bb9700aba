"""Start-up paths load only what they use: every emulator the suites start and every
provision-keys run pays its imports (benchmarks/startup_cpu.py, docs/performance.md)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def loaded_after(code: str) -> set[str]:
    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True,
                         text=True, timeout=120).stdout
    return set(json.loads(out.splitlines()[-1]))


@pytest.mark.parametrize(("code", "never"), [
    # the credentials rules only, not the Wi-Fi manager and its captive portal
    ("import provisioning.cli", {"firmware_ref.wifi.manager", "firmware_ref.wifi.portal"}),
    # the emulator serves the bench; the client side (targets, DTLS client) is not its own
    ("import rig.cli, rig.commands.emulate, rig.emulator.process",
     {"rig.target", "rig.links.dtls_client"}),
])
def test_start_up_path_leaves_unused_modules_unloaded(code: str, never: set[str]) -> None:
    assert loaded_after(code) & never == set()


def test_lazy_wifi_names_still_resolve() -> None:
    import firmware_ref.wifi as wifi
    from firmware_ref.wifi.manager import WifiManager

    assert wifi.WifiManager is WifiManager
    assert set(wifi.__all__) <= set(dir(wifi))
    with pytest.raises(AttributeError):
        _ = wifi.NoSuchThing  # type: ignore[attr-defined]
