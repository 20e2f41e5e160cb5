"""Reading images: files for map building, untrusted uploads for the server (with limits)."""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

Image.MAX_IMAGE_PIXELS = None  # we apply our own, configurable limit before decoding


class ImageError(ValueError):
    """An upload that is not a usable image; the message says why."""


def decode_upload(data: bytes, max_pixels: int) -> np.ndarray:
    """RGB uint8 of a JPEG or PNG upload; checks the pixel count from the header before decoding."""
    try:
        im = Image.open(io.BytesIO(data))
    except UnidentifiedImageError:
        raise ImageError("image is not a JPEG or PNG file") from None
    if im.format not in ("JPEG", "PNG"):
        raise ImageError(f"image format {im.format} is not accepted (JPEG or PNG)")
    w, h = im.size
    if w * h > max_pixels:
        raise ImageError(f"image has {w}x{h} = {w * h} pixels, more than the limit of {max_pixels}")
    try:
        im.load()  # raises on truncated or corrupt data (LOAD_TRUNCATED_IMAGES stays off)
        rgb = np.asarray(im.convert("RGB"))
    except (OSError, SyntaxError, ValueError) as e:
        raise ImageError(f"image cannot be decoded: {e}") from None
    return rgb


def read_image(path: Path) -> np.ndarray:
    rgb = np.asarray(Image.open(path).convert("RGB"))
    return rgb


def to_gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def resize_max(img: np.ndarray, max_side: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The image with its long side at most ``max_side`` and the factors (x, y) original/resized."""
    h, w = img.shape[:2]
    if not max_side or max(h, w) <= max_side:
        return img, np.ones(2, np.float32)
    s = max_side / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    out = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    return out, np.array([w / size[0], h / size[1]], np.float32)
