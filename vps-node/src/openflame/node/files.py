"""Node file helpers: the file of an image's features (keyed by image name) and atomic writes of
arrays and text, on the one :func:`openflame.common.files.write_atomic`."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from openflame.common.files import write_atomic, write_atomic_text


def feature_path(out_dir: Path, name: str) -> Path:
    # Image names may contain folders; keep them as folders so names never collide.
    return out_dir / f"{name}.npz"


def atomic_save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_atomic(path, buf.getvalue())


def atomic_write_text(path: Path, text: str, mode: int = 0o644) -> None:
    write_atomic_text(path, text, mode)
