"""Reading images: files for map building, untrusted uploads for the server (with limits)."""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

Image.MAX_IMAGE_PIXELS = None  # we apply our own, configurable limit before decoding


#: The photo files map building reads.
IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png"})


def list_images(image_dir: Path) -> list[str]:
    """The photos under ``image_dir`` (any depth), as sorted names relative to it."""
    names = sorted(str(p.relative_to(image_dir)) for p in image_dir.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if not names:
        raise ValueError(f"{image_dir}: no JPEG or PNG images")
    return names


def image_paths(paths: list[Path]) -> list[Path]:
    """Files as given, folders expanded to the photos under them (sorted)."""
    out: list[Path] = []
    for p in map(Path, paths):
        out += [p / n for n in list_images(p)] if p.is_dir() else [p]
    return out


def exif_focal_px(path: Path) -> float | None:
    """The focal length in pixels from a photo's EXIF (its 35 mm equivalent, or the focal length
    and the focal-plane resolution), or None when the photo does not say."""
    try:
        with Image.open(path) as im:
            w, h = im.size
            exif = im.getexif().get_ifd(0x8769)  # the Exif sub-IFD holds the focal tags
    except (OSError, ValueError):
        return None
    f35 = exif.get(0xA405)  # FocalLengthIn35mmFilm
    if f35:
        return float(f35) / 36.0 * max(w, h)
    f_mm, xres, unit = exif.get(0x920A), exif.get(0xA20E), exif.get(0xA210, 2)  # FocalLength, FocalPlaneXResolution
    if f_mm and xres:
        per_mm = float(xres) / {2: 25.4, 3: 10.0, 4: 1.0}.get(int(unit), 25.4)
        return float(f_mm) * per_mm if per_mm > 0 else None
    return None


class ImageError(ValueError):
    """An upload that is not a usable image; the message says why."""


def sample_bytes(im: Image.Image) -> int:
    """Bytes per channel sample as stored in the file (2 for 16-bit PNGs, which Pillow may present
    as 8-bit modes), read from the header: no decoding."""
    raw = " ".join(str(t.args if hasattr(t, "args") else t[-1]) for t in im.tile)
    if ";16" in raw or im.mode.startswith("I;16"):
        return 2
    if im.mode in ("I", "F") or ";32" in raw:
        return 4
    return 1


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
    depth, channels = sample_bytes(im), len(im.getbands())
    if w * h * max(3, depth * channels) > 3 * max_pixels:
        # A 16-bit or an RGBA image decodes to more bytes per pixel: the limit is in 8-bit RGB pixels.
        raise ImageError(
            f"image has {w}x{h} pixels of {channels} x {8 * depth} bits, more than the limit of "
            f"{max_pixels} 8-bit RGB pixels ({3 * max_pixels // (depth * channels)} at this depth)"
        )
    try:
        im.load()  # raises on truncated or corrupt data (LOAD_TRUNCATED_IMAGES stays off)
        rgb = np.asarray(im.convert("RGB"))
    except (OSError, SyntaxError, ValueError) as e:
        raise ImageError(f"image cannot be decoded: {e}") from None
    return rgb


def read_size(path: Path) -> tuple[int, int]:
    """(width, height) from the header."""
    with Image.open(path) as im:
        return im.size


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
