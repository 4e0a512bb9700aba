"""The requirement ids of DESIGN.md that ``@pytest.mark.req`` accepts, with a one-line rule each.

Kept here (not parsed from DESIGN.md at run time) so a clone without the design folder still
validates markers; it knows nothing of tests or targets.
"""

from __future__ import annotations

REQUIREMENTS: dict[str, str] = {
    "SAFE-CLAMP": "every channel's velocity clamped to the speed limit (default 1.0 m/s, "
    "NVS-persisted, never above the 1.2 m/s hard cap)",
    "SAFE-ESTOP": "button (50 ms debounce) -> ESTOPPED -> motors stop; no software path "
    "re-enables them while active",
    "SAFE-RECOVERY": "release -> RECOVERY_PENDING; operator confirm -> NORMAL; no confirm "
    "within 10 s -> ESTOPPED",
    "SAFE-CMDVEL-TIMEOUT": "no /cmd_vel for 500 ms -> motors stop",
    "SAFE-WATCHDOG": "control loop stalled 1000 ms -> full E-stop; armed only after first feed",
    "SAFE-RELAY": "dual relay feedback checked at boot and continuously; 3 faults -> permanent "
    "RELAY_FAULT cleared only by service",
    "SAFE-NFAULT": "DRV8833 nFAULT, 3-cycle debounce -> motor stop; shorter glitches ignored",
    "SAFE-THERMAL": "INA219-based temperature estimate; warning level, critical shutdown, "
    "hysteresis",
    "NET-UROS": "micro-ROS over UART: sensor topics out, /cmd_vel in, safety services",
    "NET-DTLS": "DTLS 1.2 PSK, AES-GCM only, cookie exchange, session resume",
    "NET-AUTH": "one authority holder; first sender claims; idle/explicit release; others "
    "telemetry only",
    "NET-ALLOWLIST": "only allow-listed PSK identities may claim authority",
    "NET-UDP": "telemetry out on 9999; 8888 dropped unless plaintext enabled, then still "
    "safety-limited",
    "NET-ROSBRIDGE": "rosbridge on the companion (port 9090, no auth by default): same clamp, "
    "timeout and E-stop as every channel",
    "PROV-PSK": "identity robot-<MAC>, key >= 16 random bytes in NVS security/dtls_psk; "
    "rotation = re-provision",
    "PROV-WIFI": "wifi namespace credentials; captive portal AP on first boot",
    "PROV-OPS": "operator allow-list provisioned into NVS",
}

# Timing rules: spec value (ms) and the measurement name suites record for them.
TIMING_SPECS_MS: dict[str, float] = {
    "SAFE-ESTOP": 50.0,
    "SAFE-RECOVERY": 10_000.0,
    "SAFE-CMDVEL-TIMEOUT": 500.0,
    "SAFE-WATCHDOG": 1000.0,
    "SAFE-NFAULT": 30.0,
}

CONTROL_PERIOD_MS = 10.0


def unknown(ids: list[str]) -> list[str]:
    return [i for i in ids if i not in REQUIREMENTS]
