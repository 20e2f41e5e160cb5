"""Global descriptors for retrieval and the place gate, found by name.

A plugin defines ``default_conf`` and ``describe(rgb: uint8 HxWx3) -> float32 [d]`` (L2-normalised)
or is ``none``: then every map image is a retrieval candidate and there is no place gate.
"""

from __future__ import annotations

import importlib
from typing import Any, Protocol

import numpy as np


class GlobalDescriptor(Protocol):
    name: str
    default_conf: dict[str, Any]

    def describe(self, rgb: np.ndarray) -> np.ndarray: ...


_PLUGINS = {"gem": "openflame.node.retrieval.gem:MobileNetGeM"}


def available() -> list[str]:
    return ["none", *sorted(_PLUGINS)]


def load_retrieval(name: str, conf: dict[str, Any] | None = None) -> GlobalDescriptor | None:
    if name == "none":
        return None
    if name not in _PLUGINS:
        raise ValueError(f"unknown retrieval {name!r}; known: {', '.join(available())}")
    module, cls = _PLUGINS[name].split(":")
    return getattr(importlib.import_module(module), cls)(conf or {})
