"""NvsSettingsStore: the layout of firmware_ref/settings.py, round trips, and the safe reading
of every malformed value."""

from __future__ import annotations

import pytest

from firmware_ref.nvs import Nvs, NvsNoSpace
from firmware_ref.nvs.commit import commit_value, is_committed_key
from firmware_ref.nvs.image import BufferFlash, build_image
from firmware_ref.nvs.settings_store import NvsSettingsStore, SettingsPersistError
from firmware_ref.partitions import DEFAULT_NVS_SIZE
from firmware_ref.settings import (
    DEFAULT_SPEED_LIMIT_MPS,
    PersistedSettings,
    PskIdentity,
    SettingsStore,
)
from rig.sim.flash import MemoryFlash, PowerCut

ROBOT = "robot-AABBCCDDEEFF"
PSK = bytes(range(32))
OP_KEY = bytes(range(100, 116))


Values = dict[str, dict[str, tuple[str, int | str | bytes]]]


def committed(values: Values) -> Values:
    """``values`` with the security/commit record provision-keys writes over them."""
    entries = [(ns, k, t, v) for ns, keys in values.items() for k, (t, v) in keys.items()]
    if not any(is_committed_key(ns, k) for ns, k, _, _ in entries):
        return values
    out = {ns: dict(keys) for ns, keys in values.items()}
    out.setdefault("security", {})["commit"] = ("string", commit_value(entries))
    return out


def provisioned_image() -> bytes:
    return build_image(
        committed({
            "security": {"dtls_id": ("string", ROBOT), "dtls_psk": ("blob", PSK)},
            "operators": {
                "count": ("u8", 2),
                "id0": ("string", "alice"),
                "key0": ("blob", OP_KEY),
                "id1": ("string", "bob"),
                "key1": ("blob", OP_KEY[::-1]),
                "allowlist": ("string", "alice\n"),
            },
            "safety": {
                "speed_lim": ("u32", 800),
                "relay_faults": ("u8", 1),
                "relay_latch": ("u8", 0),
            },
            "wifi": {"ssid": ("string", "bench-ap"), "password": ("string", "correct horse")},
        }),
        DEFAULT_NVS_SIZE,
    )


def store_for(values: Values) -> NvsSettingsStore:
    return NvsSettingsStore(Nvs(BufferFlash(build_image(committed(values), 0x3000))))


def test_is_a_settings_store() -> None:
    store: SettingsStore = NvsSettingsStore(Nvs(BufferFlash(0x3000)))
    assert store.load() == PersistedSettings()


def test_reads_the_documented_layout() -> None:
    store = NvsSettingsStore(Nvs(BufferFlash(provisioned_image())))
    s = store.load()
    assert s.robot_psk == PskIdentity(ROBOT, PSK)
    assert s.operator_psks == (PskIdentity("alice", OP_KEY), PskIdentity("bob", OP_KEY[::-1]))
    assert s.allowlist == ("alice",)
    assert s.speed_limit_mps == 0.8
    assert (s.relay_fault_count, s.relay_fault_latched) == (1, False)
    assert (s.wifi_ssid, s.wifi_password) == ("bench-ap", "correct horse")
    assert s.psk_store() == {ROBOT: PSK, "alice": OP_KEY, "bob": OP_KEY[::-1]}
    assert store.problems == []
    assert "correct horse" not in repr(s) and PSK.hex() not in repr(s)


@pytest.mark.req("SAFE-CLAMP")
def test_speed_limit_round_trip_and_hard_cap() -> None:
    flash = BufferFlash(0x3000)
    store = NvsSettingsStore(Nvs(flash))
    store.save_speed_limit(1.2)
    assert NvsSettingsStore(Nvs(flash)).load().speed_limit_mps == 1.2
    store.save_speed_limit(0.3333)
    assert Nvs(flash).get_u32("safety", "speed_lim") == 333  # the nearest whole mm/s
    with pytest.raises(ValueError, match="outside"):
        store.save_speed_limit(1.21)
    with pytest.raises(ValueError):
        store.save_speed_limit(float("nan"))
    assert NvsSettingsStore(Nvs(flash)).load().speed_limit_mps == 0.333


@pytest.mark.req("SAFE-CLAMP")
@pytest.mark.parametrize(
    "stored",
    [("u32", 1201), ("u32", 5000), ("u32", 0), ("u16", 800), ("string", "1.0"), ("i32", -1)],
)
def test_malformed_speed_limit_falls_back_to_the_default(stored: tuple[str, int | str]) -> None:
    store = store_for({"safety": {"speed_lim": stored}})
    assert store.load().speed_limit_mps == DEFAULT_SPEED_LIMIT_MPS
    assert any("speed_lim" in p for p in store.problems)


@pytest.mark.req("SAFE-RELAY")
def test_relay_faults_persist_and_latch_survives_reboot() -> None:
    flash = BufferFlash(0x3000)
    NvsSettingsStore(Nvs(flash)).save_relay_faults(2, latched=False)
    assert NvsSettingsStore(Nvs(flash)).load().relay_fault_count == 2
    NvsSettingsStore(Nvs(flash)).save_relay_faults(3, latched=True)
    s = NvsSettingsStore(Nvs(flash)).load()
    assert (s.relay_fault_count, s.relay_fault_latched) == (3, True)


@pytest.mark.req("SAFE-RELAY")
def test_latch_set_is_never_lost_to_a_power_cut() -> None:
    base = MemoryFlash(0x3000)
    NvsSettingsStore(Nvs(base)).save_relay_faults(2, latched=False)
    snapshot = base.snapshot()
    k = 0
    while True:
        flash = MemoryFlash(0x3000, snapshot)
        store = NvsSettingsStore(Nvs(flash))
        flash.fail_after(k)
        try:
            store.save_relay_faults(3, latched=True)
            done = True
        except PowerCut:
            done = False
        flash.fail_after(None)
        s = NvsSettingsStore(Nvs(flash)).load()
        # never "3 faults but not latched", never fewer faults than before
        assert s.relay_fault_count in (2, 3)
        if s.relay_fault_count == 3:
            assert s.relay_fault_latched
        if done:
            break
        k += 1
    assert k > 5


@pytest.mark.req("SAFE-RELAY")
@pytest.mark.parametrize("stored", [("u8", 2), ("u8", 255), ("u16", 1), ("string", "0")])
def test_malformed_latch_reads_as_latched(stored: tuple[str, int | str]) -> None:
    store = store_for({"safety": {"relay_latch": stored}})
    assert store.load().relay_fault_latched is True
    assert store.problems


@pytest.mark.req("SAFE-RELAY")
def test_malformed_fault_count_is_one_short_of_the_limit() -> None:
    store = store_for({"safety": {"relay_faults": ("string", "x")}})
    assert store.load().relay_fault_count == 2


@pytest.mark.req("PROV-PSK")
@pytest.mark.parametrize(
    "security",
    [
        {"dtls_id": ("string", ROBOT), "dtls_psk": ("blob", b"short")},
        {"dtls_id": ("string", ROBOT), "dtls_psk": ("blob", b"x" * 65)},
        {"dtls_id": ("string", ROBOT), "dtls_psk": ("string", "0" * 32)},
        {"dtls_id": ("string", "robot-aabbccddeeff"), "dtls_psk": ("blob", PSK)},
        {"dtls_id": ("string", ROBOT)},
        {"dtls_psk": ("blob", PSK)},
    ],
)
def test_malformed_robot_psk_means_unprovisioned(
    security: dict[str, tuple[str, int | str | bytes]],
) -> None:
    s = store_for({"security": security}).load()
    assert s.robot_psk is None and not s.provisioned


@pytest.mark.req("NET-ALLOWLIST")
def test_allowlist_absent_empty_and_malformed() -> None:
    assert store_for({"operators": {"count": ("u8", 0)}}).load().allowlist is None
    assert store_for({"operators": {"allowlist": ("string", "")}}).load().allowlist == ()
    assert store_for({"operators": {"allowlist": ("blob", b"alice")}}).load().allowlist == ()
    assert store_for(
        {"operators": {"allowlist": ("string", " alice \n\nbob\n")}}
    ).load().allowlist == ("alice", "bob")


@pytest.mark.req("PROV-OPS")
def test_operator_with_a_bad_key_is_skipped() -> None:
    store = store_for(
        {
            "operators": {
                "count": ("u8", 3),
                "id0": ("string", "alice"),
                "key0": ("blob", b"tiny"),
                "id1": ("string", "bob"),
                "key1": ("blob", OP_KEY),
            }
        }
    )
    s = store.load()
    assert s.operator_psks == (PskIdentity("bob", OP_KEY),)
    assert len(store.problems) >= 2  # key0 malformed, operator 2 missing
    assert all("tiny" not in p for p in store.problems)


@pytest.mark.req("PROV-WIFI")
def test_wifi_round_trip_and_half_credentials() -> None:
    flash = BufferFlash(0x3000)
    store = NvsSettingsStore(Nvs(flash))
    store.save_wifi("lab", "f" * 64)
    s = NvsSettingsStore(Nvs(flash)).load()
    assert (s.wifi_ssid, s.wifi_password) == ("lab", "f" * 64)
    with pytest.raises(ValueError, match="password"):
        store.save_wifi("lab", "short")
    with pytest.raises(ValueError, match="SSID"):
        store.save_wifi("x" * 33, "long enough")
    only_ssid = store_for({"wifi": {"ssid": ("string", "lab")}}).load()
    assert (only_ssid.wifi_ssid, only_ssid.wifi_password) == (None, None)


def test_a_full_partition_is_an_oserror_for_the_safety_core() -> None:
    flash = BufferFlash(0x2000)
    nvs = Nvs(flash)
    n = 0
    with pytest.raises(NvsNoSpace):
        while True:
            nvs.set_u32("fill", f"k{n}", n)
            n += 1
    with pytest.raises(SettingsPersistError) as exc:
        NvsSettingsStore(nvs).save_speed_limit(1.0)
    assert isinstance(exc.value, OSError)


def test_keys_that_do_not_match_their_commit_record_are_not_trusted() -> None:
    good = committed(
        {
            "security": {"dtls_id": ("string", ROBOT), "dtls_psk": ("blob", PSK)},
            "operators": {"count": ("u8", 1), "id0": ("string", "alice"), "key0": ("blob", OP_KEY)},
            "safety": {"speed_lim": ("u32", 700)},
        }
    )
    assert store_for(good).load().provisioned
    for tampered in (
        {**good, "operators": {**good["operators"], "key0": ("blob", OP_KEY[::-1])}},
        {**good, "operators": {**good["operators"], "allowlist": ("string", "alice")}},
        {**good, "security": {k: v for k, v in good["security"].items() if k != "commit"}},
        {**good, "operators": {"count": ("u8", 1)}},
    ):
        store = NvsSettingsStore(Nvs(BufferFlash(build_image(tampered, 0x3000))))
        s = store.load()
        assert not s.provisioned and s.provisioning_interrupted
        assert s.psk_store() == {} and s.allowlist == ()  # DTLS off, nobody may claim
        assert s.speed_limit_mps == 0.7  # the safety settings still load
        assert any("provisioning was interrupted" in p for p in store.problems)
    # a never-provisioned store is just that, not "interrupted"
    blank = NvsSettingsStore(Nvs(BufferFlash(0x3000))).load()
    assert not blank.provisioned and not blank.provisioning_interrupted
