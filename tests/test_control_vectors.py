"""Both control-protocol codecs against the same vectors (``tests/control_vectors.json``).

The firmware's codec (``firmware_ref.net.control_proto``) and the rig's own
(``rig.links.control_codec``, written from the spec) must each turn every vector's fields into
exactly its bytes and back, and refuse every invalid datagram. The vectors were built from the
spec's offset tables, not by either codec; enum values are named, so a wrong number on either
side fails here.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from firmware_ref.net import control_proto
from rig.links import control_codec

VECTORS = json.loads(Path(__file__).with_name("control_vectors.json").read_text("utf-8"))
CODECS = {"firmware": control_proto, "rig": control_codec}
FLAG_TYPES = {"Reply": "ReplyFlag", "Telemetry": "TelemetryFlag"}
ENUM_FIELDS = {
    "result": "ResultCode", "state": "WireSafetyState", "wifi_state": "WireWifiState",
    "hook": "TestHookKind",
}


def build(codec: ModuleType, vector: dict[str, Any]) -> Any:
    """The vector's message, made of the codec's own classes and enums."""
    fields = dict(vector["fields"])
    for name, enum_name in ENUM_FIELDS.items():
        if name in fields:
            fields[name] = getattr(codec, enum_name)[fields[name]]
    if "flags" in fields:
        flag_type = getattr(codec, FLAG_TYPES[vector["message"]])
        value = flag_type(0)
        for flag in fields["flags"]:
            value |= flag_type[flag]
        fields["flags"] = value
    for name in ("motor_duty", "wheel_radps"):
        if name in fields:
            fields[name] = tuple(fields[name])
    return getattr(codec, vector["message"])(**fields)


def same(got: Any, want: Any) -> bool:
    if isinstance(want, float) and math.isnan(want):
        return isinstance(got, float) and math.isnan(got)
    return bool(got == want) and type(got) is type(want)


CASES = [(side, v) for side in CODECS for v in VECTORS["valid"]]
IDS = [f"{side}: {v['name']}" for side, v in CASES]


@pytest.mark.parametrize(("side", "vector"), CASES, ids=IDS)
def test_decoding_the_vector_gives_its_fields(side: str, vector: dict[str, Any]) -> None:
    codec = CODECS[side]
    got = codec.decode(bytes.fromhex(vector["hex"]))
    want = build(codec, vector)
    assert type(got) is type(want)
    for name in want.__dataclass_fields__:
        assert same(getattr(got, name), getattr(want, name)), name


@pytest.mark.parametrize(
    ("side", "vector"),
    [(s, v) for s, v in CASES if not v.get("decode_only")],
    ids=[i for i, (_, v) in zip(IDS, CASES, strict=True) if not v.get("decode_only")],
)
def test_encoding_the_fields_gives_the_vector(side: str, vector: dict[str, Any]) -> None:
    codec = CODECS[side]
    assert codec.encode(build(codec, vector)).hex() == vector["hex"]


@pytest.mark.parametrize(
    ("side", "vector"),
    [(side, v) for side in CODECS for v in VECTORS["invalid"]],
    ids=[f"{side}: {v['name']}" for side in CODECS for v in VECTORS["invalid"]],
)
def test_both_codecs_refuse_every_invalid_datagram(side: str, vector: dict[str, Any]) -> None:
    codec = CODECS[side]
    with pytest.raises(codec.ControlProtocolError):
        codec.decode(bytes.fromhex(vector["hex"]))


def test_the_vectors_cover_every_message_type_result_code_and_state() -> None:
    valid = VECTORS["valid"]
    assert {v["message"] for v in valid} == {
        "Velocity", "Release", "SoftStop", "RecoveryConfirm", "RecoveryRequest",
        "SetSpeedLimit", "Ping", "TestHook", "Reply", "Telemetry",
    }  # fmt: skip
    results = {v["fields"]["result"] for v in valid if v["message"] == "Reply"}
    assert results == set(control_codec.ResultCode.__members__)
    states = {v["fields"]["state"] for v in valid if "state" in v["fields"]}
    assert states == set(control_codec.WireSafetyState.__members__)
