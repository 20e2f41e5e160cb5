"""Named configurations (hloc's ``confs``) and the node's settings from a file and the environment.

A *named configuration* fixes the feature extractor, the retrieval descriptor and their
options; a map is built with one and the server must use the same one (the bundle records it).
*Settings* are the server's knobs; precedence: defaults < settings file (TOML or JSON) <
environment variables ``OPENFLAME_NODE_<FIELD>`` < explicit command-line flags.
"""

from __future__ import annotations

import copy
import json
import os
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

CONFS: dict[str, dict[str, Any]] = {
    # The default: COLMAP SIFT, no model files; retrieval ranks every map image (small maps).
    "sift": {
        "features": {"name": "sift", "resize_max": 1024, "conf": {"max_num_features": 4096}},
        "retrieval": {"name": "none", "conf": {}},
    },
    # SIFT with the MobileNetV2-GeM global descriptor: retrieval and a place gate.
    "sift-gem": {
        "features": {"name": "sift", "resize_max": 1024, "conf": {"max_num_features": 4096}},
        "retrieval": {"name": "gem", "conf": {}},
    },
    "xfeat": {
        "features": {"name": "xfeat", "resize_max": 1024, "conf": {"top_k": 4096}},
        "retrieval": {"name": "gem", "conf": {}},
    },
    # Faster variant for phones' uploads: 800 px long side.
    "xfeat-800": {
        "features": {"name": "xfeat", "resize_max": 800, "conf": {"top_k": 4096}},
        "retrieval": {"name": "gem", "conf": {}},
    },
}
DEFAULT_CONF = "sift"


def get_conf(name: str) -> dict[str, Any]:
    if name not in CONFS:
        raise ValueError(f"unknown configuration {name!r}; known: {', '.join(sorted(CONFS))}")
    return copy.deepcopy(CONFS[name])


class NodeSettings(BaseModel):
    """The localization server's settings (one typed object, FastAPI-template style)."""

    model_config = ConfigDict(extra="forbid")

    map: Path | None = Field(default=None, description="map bundle directory")
    service_id: str | None = Field(default=None, description="echoed in answers")
    host: str = "127.0.0.1"
    port: int = Field(default=8080, ge=1, le=65535)
    max_image_bytes: int = Field(default=10 * 2**20, ge=1024, description="largest accepted upload")
    max_pixels: int = Field(default=24_000_000, ge=1024, description="largest accepted width x height")
    top_k: int = Field(default=5, ge=1, description="map images retrieved per query")
    place_gate: float = Field(
        default=0.5, ge=-1.0, le=1.0, description="out_of_coverage when the best global-descriptor cosine is below"
    )
    min_inliers: int = Field(default=30, ge=4, description="fewer PnP inliers give status failed")
    ransac_max_error: float = Field(default=12.0, gt=0, description="PnP inlier threshold in pixels")
    ransac_seed: int = Field(default=0, description="fixed seed: the same request gives the same pose")
    estimate_focal_length: bool = Field(
        default=False, description="treat the request's focal length as a guess and estimate it (uncalibrated photos)"
    )
    pnp_threads: int = Field(default=1, ge=1)
    workers_threads: int = Field(default=8, ge=1, description="requests processed at once")


def load_settings(path: Path | None = None, overrides: dict[str, Any] | None = None) -> NodeSettings:
    """Settings from defaults, then ``path`` (.toml or .json), then the environment, then ``overrides``."""
    values: dict[str, Any] = {}
    if path is not None:
        text = Path(path).read_text(encoding="utf-8")
        data = tomllib.loads(text) if str(path).endswith(".toml") else json.loads(text)
        values.update(data.get("node", data))
    fields = NodeSettings.model_fields
    for name in fields:
        env = os.environ.get(f"OPENFLAME_NODE_{name.upper()}")
        if env is not None:
            values[name] = env
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        return NodeSettings.model_validate(values)
    except ValidationError as e:
        raise ValueError(f"invalid node settings: {e}") from e
