"""Encrypted NVS: the firmware port's XTS-AES entry cipher against Espressif's generator in its
encrypt mode, and the nvs_keys partition format."""

from __future__ import annotations

import pytest

from firmware_ref.hal import FlashError
from firmware_ref.nvs.encrypted import (
    EncryptedFlash,
    NvsKeysError,
    NvsSecurityKeys,
    decrypt_partition,
    encrypt_partition,
    parse_keys_partition,
)
from firmware_ref.nvs.mount import nvs_flash_init
from firmware_ref.partitions import (
    DEFAULT_NVS_OFFSET,
    DEFAULT_PARTITION_TABLE,
    write_partition_table,
)
from provisioning.errors import ImageBuildError
from provisioning.image import NvsValue, generate_image, read_layout, render_csv, with_commit
from rig.sim.flash import MemoryFlash

SIZE = 0x6000
KEYS = NvsSecurityKeys(bytes(range(32)), bytes(range(100, 132)))
PSK = bytes.fromhex("c0ffee00" * 8)


def layout() -> dict[str, dict[str, NvsValue]]:
    return with_commit({
        "security": {"dtls_id": NvsValue("string", "robot-AABBCCDDEEFE"),
                     "dtls_psk": NvsValue("blob", PSK)},
        "wifi": {"ssid": NvsValue("string", "Lab"), "password": NvsValue("string", "s3cret-pass")},
        "safety": {"relay_latch": NvsValue("u8", 1)},
    })  # fmt: skip


def test_generator_encrypted_image_decrypts_to_the_plain_one_and_hides_the_key() -> None:
    csv = render_csv(layout())
    plain = generate_image(csv, SIZE)
    encrypted = generate_image(csv, SIZE, KEYS.xts_key)
    assert PSK in plain and b"s3cret-pass" in plain
    assert PSK not in encrypted and b"s3cret-pass" not in encrypted
    assert KEYS.eky not in encrypted and KEYS.tky not in encrypted
    # headers and entry-state bitmaps stay in the clear, as nvs_flash expects
    for page in range(0, SIZE, 4096):
        assert encrypted[page : page + 64] == plain[page : page + 64]
    assert decrypt_partition(encrypted, KEYS) == plain
    # and the port writes entries exactly as Espressif's generator does
    assert encrypt_partition(plain, KEYS) == encrypted
    assert read_layout(decrypt_partition(encrypted, KEYS)) == layout()


def test_wrong_keys_do_not_read_as_the_store() -> None:
    encrypted = generate_image(render_csv(layout()), SIZE, KEYS.xts_key)
    wrong = NvsSecurityKeys(KEYS.tky, KEYS.eky)
    try:
        got = read_layout(decrypt_partition(encrypted, wrong))
    except ImageBuildError:
        return  # refused as unreadable: fine
    assert got != layout()


def test_keys_partition_round_trip_and_refusals() -> None:
    part = KEYS.keys_partition()
    assert len(part) == 4096
    assert parse_keys_partition(part) == KEYS
    with pytest.raises(NvsKeysError, match="erased"):
        parse_keys_partition(b"\xff" * 4096)
    damaged = bytearray(part)
    damaged[5] ^= 1
    with pytest.raises(NvsKeysError, match="CRC"):
        parse_keys_partition(bytes(damaged))
    assert str(KEYS.eky) not in repr(KEYS) and str(KEYS.tky) not in repr(KEYS)


def test_the_unchanged_store_mounts_and_writes_an_encrypted_partition() -> None:
    flash = MemoryFlash(4 * 1024 * 1024)
    write_partition_table(flash, DEFAULT_PARTITION_TABLE)
    image = generate_image(render_csv(layout()), SIZE, KEYS.xts_key)
    flash.write(DEFAULT_NVS_OFFSET, image)
    nvs = nvs_flash_init(flash, keys=KEYS, erase_if_unusable=False)
    assert nvs.get_blob("security", "dtls_psk") == PSK
    assert nvs.get_str("wifi", "password") == "s3cret-pass"
    new_key = bytes.fromhex("5eed" * 16)
    nvs.set_blob("security", "dtls_psk", new_key)
    raw = flash.read(DEFAULT_NVS_OFFSET, SIZE)
    assert new_key not in raw and PSK not in raw
    assert nvs_flash_init(flash, keys=KEYS).get_blob("security", "dtls_psk") == new_key
    # what the port wrote is what nvs_flash (and the generator's layout) reads
    assert read_layout(decrypt_partition(raw, KEYS))["security"]["dtls_psk"].value == new_key
    with pytest.raises(FlashError, match="whole 32-byte"):
        EncryptedFlash(flash, KEYS).write(64 + 8, b"\0" * 32)
