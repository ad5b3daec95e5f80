"""Atomic ``.npz`` writes, shared by every stage that stores arrays.

``save_npz_atomic`` writes through a unique temporary name beside the target and moves it into
place with one ``os.replace``, so a crash (or a second writer) never leaves a half-written file
under the final name. The temporary name ends in ``.npz`` because ``np.savez_compressed`` would
otherwise append that suffix itself.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Any

import numpy as np


def save_npz_atomic(path: str | os.PathLike, **arrays: Any) -> None:
    """``np.savez_compressed(path, **arrays)`` through a temporary name and ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}-{uuid.uuid4().hex[:6]}.npz")
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
