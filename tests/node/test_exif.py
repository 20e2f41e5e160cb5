"""The focal length from a photo's EXIF: what `node localize` sends and what `node build` starts from."""

from __future__ import annotations

import numpy as np
from PIL import Image

from openflame.node.images import exif_focal_px


def _photo(path, w=4000, h=3000, **tags):
    im = Image.fromarray(np.zeros((h, w, 3), np.uint8))
    exif = Image.Exif()
    sub = exif.get_ifd(0x8769)
    for tag, value in tags.items():
        sub[int(tag, 16)] = value
    im.save(path, "JPEG", exif=exif)
    return path


def test_35mm_equivalent_focal_length(tmp_path):
    # A phone's 26 mm equivalent on a 4000 px wide photo: 26 / 36 x 4000 = 2889 px.
    f = exif_focal_px(_photo(tmp_path / "a.jpg", **{"0xA405": 26}))
    assert f is not None and abs(f - 2888.9) < 0.1


def test_focal_length_and_focal_plane_resolution(tmp_path):
    # 5.1 mm with 1000 px per cm on the focal plane (unit 3): 510 px.
    f = exif_focal_px(_photo(tmp_path / "b.jpg", **{"0x920A": 5.1, "0xA20E": 1000.0, "0xA210": 3}))
    assert f is not None and abs(f - 510.0) < 1e-6


def test_no_exif_and_not_a_photo(tmp_path):
    assert exif_focal_px(_photo(tmp_path / "c.jpg")) is None
    (tmp_path / "d.jpg").write_bytes(b"not an image")
    assert exif_focal_px(tmp_path / "d.jpg") is None
