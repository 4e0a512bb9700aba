"""Power cuts at every flash word write and sector erase of an NVS update (ESP-IDF's method).

For each kind of update the update is first run to completion to count its flash operations
n; then for k = 0..n a fresh copy of the store has power cut after k operations, is loaded
again (as at boot) and must hold the old or the new value, with every other key intact.
"""

from __future__ import annotations

import random
import sys
from collections.abc import Callable
from dataclasses import dataclass

import pytest

from firmware_ref.nvs import Nvs, NvsError, NvsNoSpace, NvsNotFound
from firmware_ref.nvs.encrypted import EncryptedFlash, NvsSecurityKeys
from firmware_ref.nvs.format import ENTRY_COUNT, PAGE_SIZE, PageState
from rig.sim.flash import MemoryFlash, PowerCut

Value = int | str | bytes | None  # None: the key does not exist
Key = tuple[str, str, str]  # namespace, key, type name

PAGES = 4


def read(nvs: Nvs, key: Key) -> Value:
    """The key's value whatever its type (a type change must also leave old or new)."""
    namespace, name, _type_name = key
    try:
        return nvs.get(namespace, name)[1]
    except NvsNotFound:
        return None


def write(nvs: Nvs, key: Key, value: Value) -> None:
    namespace, name, type_name = key
    if value is None:
        nvs.erase_key(namespace, name)
    else:
        nvs.set(namespace, name, type_name, value)


# None: plain NVS; keys: the same cuts on an encrypted partition (firmware_ref.nvs.encrypted)
CIPHER: NvsSecurityKeys | None = None
KEYS = NvsSecurityKeys(bytes(range(64, 96)), bytes(range(96, 128)))


def mount(flash: MemoryFlash) -> Nvs:
    return Nvs(EncryptedFlash(flash, CIPHER)) if CIPHER is not None else Nvs(flash)


def ops(flash: MemoryFlash) -> int:
    return flash.words_written + flash.sectors_erased


@dataclass
class Scenario:
    name: str
    setup: Callable[[Nvs], dict[Key, Value]]  # builds the store, returns every key's value
    key: Key
    new: Value


def assert_store(
    flash: MemoryFlash,
    expected: dict[Key, Value],
    key: Key,
    old: Value,
    new: Value,
    completed: bool,
    where: str,
    thorough: bool = True,
) -> None:
    nvs = mount(flash)  # boot: must load whatever the cut left
    got = read(nvs, key)
    allowed = (new,) if completed else (old, new)
    assert got in allowed, f"{where}: {key} is {got!r}, expected one of {allowed!r}"
    for other, value in expected.items():
        if other[:2] != key[:2]:
            assert read(nvs, other) == value, f"{where}: bystander {other} damaged"
    if not thorough:
        return
    # Loading again changes nothing, and the store still takes writes.
    again = mount(flash)
    assert read(again, key) == got
    again.set_u8("probe", "after", 1)
    assert mount(flash).get_u8("probe", "after") == 1


def run_every_cut(scenario: Scenario, capsys: pytest.CaptureFixture[str]) -> int:
    base = MemoryFlash(PAGES * PAGE_SIZE)
    expected = scenario.setup(mount(base))
    snapshot = base.snapshot()
    old = next((v for k, v in expected.items() if k[:2] == scenario.key[:2]), None)

    dry = MemoryFlash(PAGES * PAGE_SIZE, snapshot)
    nvs = mount(dry)
    start = ops(dry)
    write(nvs, scenario.key, scenario.new)
    total = ops(dry) - start
    assert total > 0

    for k in range(total + 1):
        flash = MemoryFlash(PAGES * PAGE_SIZE, snapshot)
        nvs = mount(flash)
        flash.fail_after(k)
        completed = True
        try:
            write(nvs, scenario.key, scenario.new)
        except PowerCut:
            completed = False
        flash.fail_after(None)
        assert completed == (k >= total), f"cut {k}/{total}"
        assert_store(
            flash, expected, scenario.key, old, scenario.new, completed, f"cut {k}/{total}"
        )
    with capsys.disabled():
        print(f"\n[power-loss] {scenario.name}: {total + 1} cut points tried")
    return total + 1


def _bystanders(nvs: Nvs) -> dict[Key, Value]:
    values: dict[Key, Value] = {
        ("safety", "speed_lim", "u32"): 1000,
        ("safety", "relay_latch", "u8"): 0,
        ("security", "dtls_id", "string"): "robot-AABBCCDDEEFF",
        ("security", "dtls_psk", "blob"): bytes(range(32)),
        ("misc", "neg", "i64"): -(2**63),
    }
    for key, value in values.items():
        write(nvs, key, value)
    return values


def setup_integer(nvs: Nvs) -> dict[Key, Value]:
    values = _bystanders(nvs)
    values[("safety", "relay_faults", "u8")] = 2
    write(nvs, ("safety", "relay_faults", "u8"), 2)
    return values


def setup_string(nvs: Nvs) -> dict[Key, Value]:
    values = _bystanders(nvs)
    values[("wifi", "ssid", "string")] = "old network"
    write(nvs, ("wifi", "ssid", "string"), "old network")
    return values


BLOB_OLD = random.Random(1).randbytes(1200)
BLOB_NEW = random.Random(2).randbytes(1200)


def setup_blob(nvs: Nvs) -> dict[Key, Value]:
    """An old blob, then padding so the active page has 400..800 bytes left: the new
    version must start there (ESP-IDF's 400-byte rule) and continue on the next page."""
    values = _bystanders(nvs)
    values[("certs", "bundle", "blob")] = BLOB_OLD
    write(nvs, ("certs", "bundle", "blob"), BLOB_OLD)
    n = 0
    while not 400 <= nvs._current.var_data_tailroom() <= 800:  # white-box: page geometry
        values[("pad", f"p{n}", "u8")] = n % 256
        write(nvs, ("pad", f"p{n}", "u8"), n % 256)
        n += 1
    return values


def setup_page_fill(nvs: Nvs) -> dict[Key, Value]:
    """Every page holding live and erased entries, one free page left and the active page
    full, so the next update marks it FULL and reclaims a page: FREEING, copy, erase."""
    values = _bystanders(nvs)
    counter: Key = ("safety", "counter", "u32")
    n = 0
    while True:
        if n % 4 == 0:
            key: Key = ("log", f"u{n}", "u16")
            values[key] = n
            write(nvs, key, n)
        else:
            write(nvs, counter, n)
            values[counter] = n
        n += 1
        # white-box: stop at the exact state the scenario needs
        last = nvs._page_list[-1]
        if len(nvs._free) == 1 and last.state == PageState.ACTIVE and last.next_free == ENTRY_COUNT:
            break
    return values


def setup_absent(nvs: Nvs) -> dict[Key, Value]:
    values = _bystanders(nvs)
    values[("fresh", "key", "string")] = None
    return values


SCENARIOS = [
    Scenario("integer update", setup_integer, ("safety", "relay_faults", "u8"), 3),
    Scenario("string update", setup_string, ("wifi", "ssid", "string"), "a new network name"),
    Scenario("multi-page blob update", setup_blob, ("certs", "bundle", "blob"), BLOB_NEW),
    # new chunk 0x80 lands on the same ACTIVE page as the old chunk 0x00 and its index
    Scenario(
        "one-chunk blob update on the same page",
        setup_integer,
        ("security", "dtls_psk", "blob"),
        bytes(range(100, 148)),
    ),
    Scenario("update filling a page (reclaim)", setup_page_fill, ("safety", "counter", "u32"), 1),
    Scenario("new key in a new namespace", setup_absent, ("fresh", "key", "string"), "created"),
    Scenario("blob erase", setup_blob, ("certs", "bundle", "blob"), None),
    Scenario("type change string -> blob", setup_string, ("wifi", "ssid", "blob"), b"\x01\x02"),
]


@pytest.mark.parametrize("scenario", SCENARIOS, ids=[s.name for s in SCENARIOS])
def test_every_cut_point_leaves_old_or_new(
    scenario: Scenario, capsys: pytest.CaptureFixture[str]
) -> None:
    tried = run_every_cut(scenario, capsys)
    assert tried > 1


ENCRYPTED = [s for s in SCENARIOS if s.name in (
    "integer update", "multi-page blob update", "new key in a new namespace",
)]  # fmt: skip


@pytest.mark.parametrize("scenario", ENCRYPTED, ids=[s.name for s in ENCRYPTED])
def test_every_cut_point_leaves_old_or_new_on_encrypted_pages(
    scenario: Scenario, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sys.modules[__name__], "CIPHER", KEYS)
    base = MemoryFlash(PAGES * PAGE_SIZE)
    scenario.setup(mount(base))
    assert bytes(range(32)) not in base.snapshot()  # the bystander PSK is ciphertext on flash
    tried = run_every_cut(scenario, capsys)
    assert tried > 1


def test_blob_scenario_really_spans_pages() -> None:
    flash = MemoryFlash(PAGES * PAGE_SIZE)
    nvs = Nvs(flash)
    setup_blob(nvs)
    nvs.set_blob("certs", "bundle", BLOB_NEW)
    chunks = [
        (page.number, entry.chunk_index)
        for page in nvs._page_list
        for entry in page.items.values()
        if entry.key == b"bundle" and entry.type == 0x42
    ]
    assert len(chunks) == 2 and chunks[0][0] != chunks[1][0]
    assert {c for _, c in chunks} == {0x80, 0x81}  # the update flipped the chunk version


def test_page_fill_scenario_really_reclaims() -> None:
    flash = MemoryFlash(PAGES * PAGE_SIZE)
    nvs = Nvs(flash)
    setup_page_fill(nvs)
    erased_before = flash.sectors_erased
    written_before = flash.words_written
    nvs.set_u32("safety", "counter", 1)
    assert flash.sectors_erased == erased_before + 1  # one page was freed by the reclaim
    assert flash.words_written - written_before > 100  # ... after copying its live entries


def test_cut_during_recovery_of_an_interrupted_reclaim(capsys: pytest.CaptureFixture[str]) -> None:
    """A second power cut while boot redoes an interrupted reclaim (FREEING page)."""
    base = MemoryFlash(PAGES * PAGE_SIZE)
    expected = setup_page_fill(Nvs(base))
    key: Key = ("safety", "counter", "u32")
    old = expected[key]
    snapshot = base.snapshot()
    tried = 0
    for k in range(4, 300, 29):  # cuts inside the copy of the page being freed
        flash = MemoryFlash(PAGES * PAGE_SIZE, snapshot)
        nvs = Nvs(flash)
        flash.fail_after(k)
        try:
            write(nvs, key, 1)
            continue  # finished: not a reclaim cut
        except PowerCut:
            pass
        flash.fail_after(None)
        cut_image = flash.snapshot()
        probe = MemoryFlash(PAGES * PAGE_SIZE, cut_image)
        start = ops(probe)
        Nvs(probe)
        recovery_ops = ops(probe) - start
        for j in range(0, recovery_ops, 23):
            again = MemoryFlash(PAGES * PAGE_SIZE, cut_image)
            again.fail_after(j)
            with pytest.raises(PowerCut):
                Nvs(again)
            again.fail_after(None)
            assert_store(again, expected, key, old, 1, False, f"cut {k} then {j}")
            tried += 1
    assert tried > 50
    with capsys.disabled():
        print(f"\n[power-loss] second cut during reclaim recovery: {tried} cut pairs tried")


# -- seeded random variant (ESP-IDF's "monkey" test) ----------------------------------------

RANDOM_KEYS: list[Key] = [
    ("app", "u8", "u8"),
    ("app", "i16", "i16"),
    ("app", "u32", "u32"),
    ("app", "i64", "i64"),
    ("app", "str", "string"),
    ("app", "long_str", "string"),
    ("cfg", "blob", "blob"),
    ("cfg", "page_blob", "blob"),
    ("cfg", "multi_blob", "blob"),
    ("cfg", "flag", "u8"),
    ("cfg", "name", "string"),
]


def random_value(rng: random.Random, key: Key) -> Value:
    _, name, type_name = key
    if rng.random() < 0.08:
        return None  # erase
    if type_name == "u8":
        return rng.randrange(256)
    if type_name == "i16":
        return rng.randrange(-(2**15), 2**15)
    if type_name == "u32":
        return rng.randrange(2**32)
    if type_name == "i64":
        return rng.randrange(-(2**63), 2**63)
    if type_name == "string":
        length = {"long_str": rng.randrange(200, 900)}.get(name, rng.randrange(0, 40))
        return "".join(rng.choice("abcdefghij") for _ in range(length))
    length = {"page_blob": rng.randrange(1000, 3000), "multi_blob": rng.randrange(4100, 6000)}.get(
        name, rng.randrange(1, 100)
    )
    return rng.randbytes(length)


def test_seeded_random_power_cuts(capsys: pytest.CaptureFixture[str]) -> None:
    size = 6 * PAGE_SIZE
    runs = 0
    writes = 0
    for seed in range(40):
        rng = random.Random(seed)
        flash = MemoryFlash(size)
        model: dict[Key, Value] = dict.fromkeys(RANDOM_KEYS)
        nvs = Nvs(flash)
        flash.fail_after(rng.randrange(0, 8000))
        pending: tuple[Key, Value] | None = None
        try:
            for _ in range(400):
                key = rng.choice(RANDOM_KEYS)
                value = random_value(rng, key)
                pending = (key, value)
                try:
                    if value is None and model[key] is None:
                        pending = None
                        continue
                    write(nvs, key, value)
                except NvsNoSpace:
                    pending = None
                    continue  # refused cleanly: the old value stays
                model[key] = value
                pending = None
                writes += 1
        except PowerCut:
            pass
        flash.fail_after(None)
        runs += 1
        try:
            after = Nvs(flash)
        except NvsError as exc:  # pragma: no cover - would be the bug this test looks for
            raise AssertionError(f"seed {seed}: reload failed: {exc}") from exc
        for key in RANDOM_KEYS:
            got = read(after, key)
            allowed = [model[key]]
            if pending is not None and pending[0] == key:
                allowed.append(pending[1])
            assert got in allowed, f"seed {seed}: {key} = {got!r:.60}, expected one of the model's"
    with capsys.disabled():
        print(f"\n[power-loss] seeded random: {runs} runs, {writes} completed writes")
