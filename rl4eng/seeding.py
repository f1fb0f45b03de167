"""Independent random streams from one user seed.

Training, baseline tuning and evaluation each draw from their own stream, derived from
``(seed, purpose)`` with NumPy's ``SeedSequence``. So the evaluation starts never coincide with
training starts, even when a user passes the same number as ``seed`` and ``eval.seed``.
"""

from __future__ import annotations

import random
import zlib

import numpy as np

__all__ = ["EVAL_SEED", "derive_seed", "seed_everything"]

#: the seed of the standard evaluation set (initial states of the 200 evaluation episodes).
EVAL_SEED = 1000


def derive_seed(seed: int, purpose: str) -> int:
    """A 63-bit seed for ``purpose`` (e.g. ``"train"``, ``"eval"``, ``"tune"``) derived from ``seed``."""
    key = zlib.crc32(purpose.encode())
    state = np.random.SeedSequence(int(seed), spawn_key=(key,)).generate_state(2, dtype=np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & ((1 << 63) - 1)


def seed_everything(seed: int) -> None:
    """Seed the global generators the TorchRL modules draw from (exploration, buffer sampling)."""
    import torch

    stream = derive_seed(seed, "global")
    torch.manual_seed(stream)
    np.random.seed(stream % (2**32))  # noqa: NPY002 (third-party code may draw from it)
    random.seed(stream)
