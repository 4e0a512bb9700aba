"""Pre-shared key generation from the operating system's CSPRNG (``secrets``).

Knows nothing of identities, NVS or files; a key object never shows its bytes in a repr.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable

from provisioning.errors import KeyLengthError

DEFAULT_KEY_BYTES = 32
MIN_KEY_BYTES = 16  # PROV-PSK: a key shorter than 16 random bytes is refused
MAX_KEY_BYTES = 64  # the firmware's PSK store holds 16..64 bytes (settings.py)

RandomSource = Callable[[int], bytes]


def check_key_bytes(n: int) -> int:
    if n < MIN_KEY_BYTES:
        raise KeyLengthError(
            f"--key-bytes {n} is too short: a PSK needs at least {MIN_KEY_BYTES} random bytes"
        )
    if n > MAX_KEY_BYTES:
        raise KeyLengthError(
            f"--key-bytes {n} is too long: the firmware stores PSKs of at most "
            f"{MAX_KEY_BYTES} bytes"
        )
    return n


def generate_psk(n: int = DEFAULT_KEY_BYTES, source: RandomSource = secrets.token_bytes) -> bytes:
    """``n`` fresh random bytes; ``source`` is injectable only so tests can prove it is used."""
    check_key_bytes(n)
    key = source(n)
    if len(key) != n:
        raise KeyLengthError(f"the random source returned {len(key)} bytes instead of {n}")
    return key
