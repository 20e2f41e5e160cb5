"""Plug-ins shipped by another distribution: an entry point is all it takes, for extractors,
global descriptors and detectors alike (one loader, openflame.common.plugins)."""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest

from openflame.common.plugins import PluginError
from openflame.node import extractors, masking, retrieval


@pytest.fixture
def installed_plugins(tmp_path, monkeypatch):
    """A distribution installed the way pip leaves one: a module and a dist-info with entry points."""
    (tmp_path / "acme_vps.py").write_text(
        textwrap.dedent(
            """
            import numpy as np
            from openflame.node.extractors import Features

            class Corners:
                name = "corners"
                default_conf = {"top_k": 8}
                match_conf = {}

                def __init__(self, conf):
                    self.conf = {**self.default_conf, **conf}

                def extract(self, gray):
                    k = self.conf["top_k"]
                    return Features(np.zeros((k, 2), np.float32), np.ones((k, 4), np.float32), np.ones(k, np.float32))

            class Mean:
                name = "mean"
                default_conf = {}

                def __init__(self, conf):
                    pass

                def describe(self, rgb):
                    return rgb.reshape(-1, 3).mean(0).astype(np.float32)
            """
        )
    )
    info = tmp_path / "acme_vps-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: acme-vps\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[openflame.extractors]\ncorners = acme_vps:Corners\n\n[openflame.retrieval]\nmean = acme_vps:Mean\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    sys.modules.pop("acme_vps", None)


def test_an_installed_extractor_and_descriptor_are_found_by_name(installed_plugins):
    assert "corners" in extractors.available() and "sift" in extractors.available()
    f = extractors.load_extractor("corners", {"top_k": 5}).extract(np.zeros((10, 10), np.uint8))
    assert f.keypoints.shape == (5, 2)
    assert "mean" in retrieval.available()
    d = retrieval.load_retrieval("mean").describe(np.full((4, 4, 3), 7, np.uint8))
    assert np.allclose(d, 7)


def test_an_unknown_name_lists_what_is_there(installed_plugins):
    with pytest.raises(PluginError, match="known: corners, sift, xfeat"):
        extractors.load_extractor("surf")
    with pytest.raises(ValueError, match="unknown detector 'dino'; known: centernet, yolo"):
        masking.ObjectMasker("dino")
