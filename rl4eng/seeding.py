"""Independent random streams from one user seed.

Training, baseline tuning and evaluation each draw from their own stream, derived from
``(seed, purpose)`` with NumPy's ``SeedSequence``. So the evaluation starts never coincide with
training starts, even when a user passes the same number as ``seed`` and ``eval.seed``.
"""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["derive_seed"]


def derive_seed(seed: int, purpose: str) -> int:
    """A 63-bit seed for ``purpose`` (e.g. ``"train"``, ``"eval"``, ``"tune"``) derived from ``seed``."""
    key = zlib.crc32(purpose.encode())
    state = np.random.SeedSequence(int(seed), spawn_key=(key,)).generate_state(2, dtype=np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & ((1 << 63) - 1)
