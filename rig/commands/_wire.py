"""Numbers as the wire carries them, for the commands' JSON output.

A float32 field decoded into a Python float reads 0.800000011920929; :func:`f32` gives the
shortest decimal that packs to the same float32 (0.8), so JSON shows what the board sent.
"""

from __future__ import annotations

import math
import struct

_F32 = struct.Struct("<f")


def f32(x: float) -> float:
    """The shortest decimal that round-trips through float32 to the same bits as ``x``."""
    if not math.isfinite(x):
        return x
    try:
        want = _F32.pack(x)
    except OverflowError:  # not a float32 at all: nothing to round
        return x
    for digits in range(1, 10):  # 9 significant digits always round-trip a float32
        candidate = float(f"{x:.{digits}g}")
        if _F32.pack(candidate) == want:
            return candidate
    return x
