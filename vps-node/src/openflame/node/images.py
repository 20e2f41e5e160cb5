"""Reading images: files for map building, untrusted uploads for the server (with limits)."""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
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
    """RGB uint8 of a JPEG or PNG upload at full size; checks the pixel count from the header before
    decoding (:func:`decode_query` is what the server uses: it bounds the decoded image too)."""
    return decode_query(data, max_pixels, None, None).rgb


@dataclass(frozen=True)
class Decoded:
    """An upload decoded for localization: ``rgb`` (possibly reduced) and the file's own size."""

    rgb: np.ndarray
    width: int  # the file's width and height (what the request's intrinsics describe)
    height: int

    @property
    def reduced(self) -> bool:
        return (self.rgb.shape[1], self.rgb.shape[0]) != (self.width, self.height)


def decode_query(data: bytes, max_pixels: int, max_decoded_pixels: int | None, side: int | None) -> Decoded:
    """A JPEG or PNG upload decoded no larger than localization uses, its cost bounded before any
    pixel is decoded (docs/node-guide.md "Admission").

    - ``max_pixels`` (the manifest's cap) is checked on the header's width x height;
    - a JPEG whose long side is over twice ``side`` (the long side the features are extracted at)
      is decoded reduced (libjpeg's DCT scaling by 1/2, 1/4 or 1/8: Pillow's ``draft``) to the
      smallest size whose long side is still at least ``side``, so a 12 Mpx photo costs a quarter
      or less of its full decode, and is never upscaled again;
    - the size that will then be decoded (a PNG has no reduced decoding: its full size), in 8-bit
      RGB pixels, must be at most ``max_decoded_pixels``; an image over it is refused before
      decoding (413). Pillow allocates what the header says, whatever the file's bytes (a 35 KB
      all-black PNG of 12 Mpx decodes to 36 MB), so this bound is on memory and time both.
    """
    im, w, h, dw, dh = _open_checked(data, max_pixels, max_decoded_pixels, side)
    try:
        im.load()  # raises on truncated or corrupt data (LOAD_TRUNCATED_IMAGES stays off)
        rgb = np.asarray(im.convert("RGB"))
    except (OSError, SyntaxError, ValueError) as e:
        raise ImageError(f"image cannot be decoded: {e}") from None
    if rgb.shape[0] * rgb.shape[1] > dw * dh:  # never more than was checked
        raise ImageError(f"image decoded to {rgb.shape[1]}x{rgb.shape[0]}, more than its header's {dw}x{dh}")
    return Decoded(rgb, w, h)


def probe_upload(data: bytes, max_pixels: int, max_decoded_pixels: int | None, side: int | None) -> None:
    """The checks :func:`decode_query` makes before decoding, alone (the header only: well under
    a millisecond): the server runs them before the request takes a place (admission.py), so an
    image that will be refused costs no place."""
    _open_checked(data, max_pixels, max_decoded_pixels, side)


def _open_checked(
    data: bytes, max_pixels: int, max_decoded_pixels: int | None, side: int | None
) -> tuple[Image.Image, int, int, int, int]:
    """The opened (not decoded) image, set to decode reduced when it may, with the file's and the
    decoded width and height; ImageError for anything :func:`decode_query` refuses before decoding."""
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
    if im.format == "JPEG" and side and max(w, h) >= 2 * side:
        s = side / max(w, h)
        # draft picks the largest reduction whose result is at least the requested size
        im.draft("RGB", (max(1, math.ceil(w * s)), max(1, math.ceil(h * s))))
    dw, dh = im.size
    cost = dw * dh * max(3, depth * channels) // 3
    if max_decoded_pixels is not None and cost > max_decoded_pixels:
        what = "a PNG decodes at full size" if im.format == "PNG" else "decoded"
        raise ImageError(
            f"image has {w}x{h} pixels ({what}: {dw}x{dh}, {cost} 8-bit RGB pixels), more than this node "
            f"decodes ({max_decoded_pixels} pixels): send a JPEG or a smaller image"
        )
    return im, w, h, dw, dh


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
