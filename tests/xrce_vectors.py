"""Byte vectors shared by the XRCE tests, each with its source.

[FS] shared/reference/xrce-dds.md section 5: CREATE payloads observed on a loopback pty between
eProsima's Micro-XRCE-DDS client and agent (the submessage payload after its 4-byte header).
"""

from __future__ import annotations

H = bytes.fromhex

FS_PARTICIPANT = (
    H("000A 0001 01 03 0000 13000000 00 01 0000 0B000000") + b"esp32_node\x00" + H("00 0000")
)
FS_TOPIC = (
    H("000B 0002 02 03 0000 3F000000 18000000")
    + b"rt/emergency_stop_state\x00"
    + H("00 01 0000 1B000000")
    + b"std_msgs::msg::dds_::Bool_\x00"
    + H("0001")
)
FS_PUBLISHER = H("000C 0003 03 03 0000 02000000 00 00 0001")
FS_DATAWRITER = H("000D 0005 05 03 0000 0E000000 0002 01 00 0200 01 00 0A00 00 00 00 00 0003")
