"""The NVS image provision-keys builds: Espressif's generator, read back value for value."""

from __future__ import annotations

import csv
import io
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_ref.settings import PskIdentity
from provisioning.errors import ImageBuildError
from provisioning.image import (
    Layout,
    NvsValue,
    ProvisioningPlan,
    build_image,
    compare_layouts,
    generate_image,
    is_secret,
    read_layout,
    render_csv,
)

ROBOT = PskIdentity("robot-AABBCCDDEEFE", bytes(range(32)))
ALICE = PskIdentity("op-alice", bytes(range(64, 96)))
BOB = PskIdentity("op-bob", bytes(range(200, 216)))


def full_plan() -> ProvisioningPlan:
    return ProvisioningPlan(
        robot=ROBOT,
        operators=(ALICE, BOB),
        speed_lim_mm_s=800,
        wifi_ssid='Lab, "5G" café',
        wifi_password='pa,ss"wo#rd 1',
        relay_faults=2,
        relay_latch=1,
    )


@pytest.mark.req("PROV-PSK")
@pytest.mark.req("PROV-OPS")
@pytest.mark.req("PROV-WIFI")
def test_layout_is_the_settings_py_layout() -> None:
    layout = full_plan().layout()
    assert list(layout) == ["safety", "wifi", "operators", "security"]  # robot key last
    assert layout["security"]["dtls_id"] == NvsValue("string", ROBOT.identity)
    assert layout["security"]["dtls_psk"] == NvsValue("blob", ROBOT.key)
    ops = layout["operators"]
    assert ops["count"] == NvsValue("u8", 2)
    assert ops["id0"] == NvsValue("string", "op-alice") and ops["key0"].value == ALICE.key
    assert ops["id1"] == NvsValue("string", "op-bob") and ops["key1"].value == BOB.key
    assert ops["allowlist"] == NvsValue("string", "op-alice\nop-bob")
    assert layout["safety"] == {
        "speed_lim": NvsValue("u32", 800),
        "relay_faults": NvsValue("u8", 2),
        "relay_latch": NvsValue("u8", 1),
    }
    assert layout["wifi"]["ssid"].value == 'Lab, "5G" café'


@pytest.mark.req("NET-ALLOWLIST")
def test_no_operators_means_no_allowlist_and_no_operators_namespace() -> None:
    layout = ProvisioningPlan(robot=ROBOT).layout()
    assert list(layout) == ["security"]
    assert ProvisioningPlan(robot=ROBOT).allowlist is None


def test_csv_round_trips_through_the_csv_module_with_awkward_values() -> None:
    text = render_csv(full_plan().layout())
    rows = list(csv.DictReader(io.StringIO(text)))
    assert rows[0] == {"key": "safety", "type": "namespace", "encoding": "", "value": ""}
    by_key = {r["key"]: r for r in rows}
    assert by_key["password"]["value"] == 'pa,ss"wo#rd 1'
    assert by_key["allowlist"]["value"] == "op-alice\nop-bob"
    assert by_key["dtls_psk"]["encoding"] == "hex2bin"
    assert by_key["speed_lim"]["encoding"] == "u32"


def test_in_memory_generation_is_byte_identical_to_the_generator_cli(tmp_path: Path) -> None:
    text = render_csv(full_plan().layout())
    (tmp_path / "in.csv").write_text(text, encoding="utf-8")
    subprocess.run(
        [sys.executable, "-m", "esp_idf_nvs_partition_gen", "generate",
         str(tmp_path / "in.csv"), str(tmp_path / "out.bin"), "0x6000"],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    assert generate_image(text, 0x6000) == (tmp_path / "out.bin").read_bytes()


@pytest.mark.parametrize("size", [0x2000, 0x6001, 0x5800])
def test_bad_partition_sizes_are_refused(size: int) -> None:
    with pytest.raises(ImageBuildError, match="multiple of 0x1000 and at least 0x3000"):
        generate_image(render_csv(full_plan().layout()), size)


def test_settings_that_do_not_fit_are_a_clear_error() -> None:
    ops = tuple(PskIdentity(f"op-{n:02d}", bytes(64)) for n in range(60))
    with pytest.raises(ImageBuildError, match="do not fit the 0x3000-byte nvs partition"):
        generate_image(render_csv(ProvisioningPlan(robot=ROBOT, operators=ops).layout()), 0x3000)


def test_secret_keys_are_the_psks_and_the_wifi_password() -> None:
    assert is_secret("security", "dtls_psk")
    assert is_secret("operators", "key0") and is_secret("operators", "key17")
    assert is_secret("wifi", "password")
    assert not is_secret("security", "dtls_id")
    assert not is_secret("operators", "keyring") and not is_secret("operators", "id0")
    assert not is_secret("wifi", "ssid")


def test_nvs_values_check_their_type_and_range_and_hide_their_value() -> None:
    with pytest.raises(ImageBuildError, match="does not fit an NVS u8"):
        NvsValue("u8", 256)
    with pytest.raises(ImageBuildError, match="does not fit an NVS i8"):
        NvsValue("i8", -129)
    with pytest.raises(ImageBuildError, match="holds bytes"):
        NvsValue("blob", "text")
    assert "secret" not in repr(NvsValue("string", "secret"))


# -- read back with firmware_ref.nvs ---------------------------------------------


@pytest.mark.req("PROV-PSK")
def test_built_image_reads_back_value_for_value_with_firmware_ref_nvs() -> None:
    layout = full_plan().layout()
    image = build_image(layout, 0x6000)
    assert len(image) == 0x6000
    back = read_layout(image)
    assert compare_layouts(layout, back) == []
    assert back == layout


def test_compare_layouts_names_keys_not_values() -> None:
    want: Layout = {"wifi": {"password": NvsValue("string", "hunter2hunter2")}}
    got: Layout = {
        "wifi": {"password": NvsValue("string", "other-password")},
        "x": {"y": NvsValue("u8", 1)},
    }
    problems = compare_layouts(want, got)
    assert problems == ["wifi/password: value differs", "x/y: not expected"]
    assert "hunter2" not in " ".join(problems)


def test_strings_the_generator_would_cut_are_refused() -> None:
    layout: Layout = {"ns": {"notes": NvsValue("string", "first line\n# second line")}}
    with pytest.raises(ImageBuildError, match="ns/notes has a line starting with '#'"):
        render_csv(layout)
    with pytest.raises(ImageBuildError, match="NUL"):
        NvsValue("string", "a\x00b")
