"""Where ONNX model files are found: an explicit path, $OPENFLAME_MODELS, or ../shared/models.

The default configuration (``sift``) needs none of these files.
"""

from __future__ import annotations

import os
from pathlib import Path

_REPO = Path(__file__).resolve().parents[4]


def model_dirs() -> list[Path]:
    dirs = []
    if env := os.environ.get("OPENFLAME_MODELS"):
        dirs.append(Path(env))
    shared = Path(os.environ.get("OPENFLAME_SHARED", _REPO.parent / "shared"))
    dirs += [_REPO / "vps-node" / "models", shared / "models"]
    return dirs


def find_model(name_or_path: str) -> Path:
    """The path of a model file, or a FileNotFoundError that lists where it was looked for."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    tried = [d / name_or_path for d in model_dirs()]
    for c in tried:
        if c.is_file():
            return c
    raise FileNotFoundError(
        f"model file {name_or_path!r} not found (looked in: {', '.join(str(t) for t in tried)}); "
        "set OPENFLAME_MODELS or pass a path"
    )


def onnx_session(path: Path, threads: int):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    # InferenceSession.run is thread-safe and releases the GIL: one session serves all requests.
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
