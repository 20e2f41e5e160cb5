"""Global descriptors for retrieval and the place gate, found by name.

A plugin defines ``default_conf`` and ``describe(rgb: uint8 HxWx3) -> float32 [d]`` (L2-normalised)
or is ``none``: then every map image is a retrieval candidate and there is no place gate.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from openflame.common import plugins


class GlobalDescriptor(Protocol):
    name: str
    default_conf: dict[str, Any]

    def describe(self, rgb: np.ndarray) -> np.ndarray: ...


_PLUGINS = {"gem": "openflame.node.retrieval.gem:MobileNetGeM"}


#: The entry-point group where other distributions add global descriptors.
GROUP = "openflame.retrieval"


def available() -> list[str]:
    return ["none", *plugins.names(_PLUGINS, GROUP)]


def load_retrieval(name: str, conf: dict[str, Any] | None = None) -> GlobalDescriptor | None:
    if name == "none":
        return None
    return plugins.load("retrieval", name, _PLUGINS, GROUP)(conf or {})
