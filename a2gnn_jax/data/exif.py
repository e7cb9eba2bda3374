"""A photo's focal length in pixels from its EXIF tags (Pillow).

Two ways, in this order:
1. `FocalLengthIn35mmFilm` (the 35 mm-equivalent focal, mm): the long side of a 35 mm
   frame is 36 mm, so `f_px = f35 / 36 * max(width, height)`; it survives resizing;
2. `FocalLength` (mm) with `FocalPlaneXResolution` (sensor pixels per
   `FocalPlaneResolutionUnit`: 2 inch, the EXIF default, 3 cm, 4 mm, 5 micrometre):
   `f_px = FocalLength * FocalPlaneXResolution / unit_mm`. The resolution is the sensor's
   full one, so a photo resized after it was taken gets a focal too long or too short:
   the 35 mm tag comes first for this reason.

The tags are looked up in the Exif sub-IFD and, for writers that flatten them, in IFD0.
A photo without them (or with a zero, negative or non-finite value) has no EXIF focal.
"""
from __future__ import annotations

import dataclasses
import math
import pathlib
from typing import Optional

import PIL.Image
from PIL.ExifTags import IFD, Base

FULL_FRAME_LONG_SIDE_MM = 36.0
# FocalPlaneResolutionUnit -> millimetres (EXIF 2.3; 2 = inch is the default when absent).
RESOLUTION_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
DEFAULT_RESOLUTION_UNIT = 2


@dataclasses.dataclass(frozen=True)
class ExifFocal:
    """A focal length read from EXIF.

    Attributes:
      focal_px: the focal length in pixels of the image as stored.
      source: the tags it came from, e.g. "FocalLengthIn35mmFilm 28 mm".
    """

    focal_px: float
    source: str


def _positive(value) -> Optional[float]:
    try:
        number = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return number if math.isfinite(number) and number > 0 else None


def read_focal_tags(path: str | pathlib.Path) -> dict[str, float]:
    """The focal-length tags of a photo: a dict with those of `FocalLengthIn35mmFilm`,
    `FocalLength`, `FocalPlaneXResolution`, `FocalPlaneResolutionUnit` it holds with a
    positive finite value ({} for a photo without EXIF or a file Pillow cannot open)."""
    try:
        with PIL.Image.open(path) as image:
            exif = image.getexif()
            sub_ifd = exif.get_ifd(IFD.Exif)
    except (OSError, ValueError, SyntaxError, PIL.Image.DecompressionBombError):
        return {}
    tags = {}
    for tag in (Base.FocalLengthIn35mmFilm, Base.FocalLength, Base.FocalPlaneXResolution,
                Base.FocalPlaneResolutionUnit):
        value = _positive(sub_ifd.get(tag, exif.get(tag)))
        if value is not None:
            tags[tag.name] = value
    return tags


def focal_from_exif(path: str | pathlib.Path, width: int, height: int) -> Optional[ExifFocal]:
    """The photo's focal length in pixels from its EXIF tags (module doc), None without.

    Args:
      width, height: the image's size in pixels, as decoded.
    """
    if width < 1 or height < 1:
        raise ValueError(f"focal_from_exif: {path}: image size must be positive, got "
                         f"{width}x{height}")
    tags = read_focal_tags(path)
    if "FocalLengthIn35mmFilm" in tags:
        f35 = tags["FocalLengthIn35mmFilm"]
        return ExifFocal(f35 / FULL_FRAME_LONG_SIDE_MM * max(width, height),
                         f"FocalLengthIn35mmFilm {f35:g} mm")
    if "FocalLength" in tags and "FocalPlaneXResolution" in tags:
        unit = int(tags.get("FocalPlaneResolutionUnit", DEFAULT_RESOLUTION_UNIT))
        if unit not in RESOLUTION_UNIT_MM:
            return None
        focal_mm = tags["FocalLength"]
        pixels_per_mm = tags["FocalPlaneXResolution"] / RESOLUTION_UNIT_MM[unit]
        return ExifFocal(focal_mm * pixels_per_mm,
                         f"FocalLength {focal_mm:g} mm, FocalPlaneXResolution")
    return None
