"""Decode a request's base64 image into an RGB PIL image, inside the configured limits.

The checks run cheapest first: encoded length, base64, decoded size, the format and dimensions from the header
(before any pixel is decoded, so a small file claiming 100k x 100k pixels costs nothing), then the full decode,
which is where truncated or corrupt files fail.
"""

from __future__ import annotations

import base64
import binascii
import io
import re
from dataclasses import dataclass

from PIL import Image, UnidentifiedImageError

from .errors import ApiError

FORMATS = ("PNG", "JPEG")
_SIGNATURES = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff")
_DATA_URL = re.compile(r"^data:image/[A-Za-z0-9.+\-]+;base64,", re.IGNORECASE)


@dataclass(frozen=True)
class ImageLimits:
    max_bytes: int
    max_pixels: int


def decode_image(data: str, limits: ImageLimits, field: str = "image") -> Image.Image:
    """The request field ``field`` (``image``, or ``oracle_images.<i>``) as an RGB image; 400 naming it otherwise."""

    def _bad(code: str, message: str) -> ApiError:
        return ApiError(400, code, message.replace("image", field, 1), field=field)

    encoded = _DATA_URL.sub("", data.strip(), count=1)
    if len(encoded) > 4 * (limits.max_bytes // 3 + 1):
        raise _bad("image_too_large", f"image is over the limit of {limits.max_bytes} bytes")
    try:
        raw = base64.b64decode(encoded, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise _bad("invalid_image", f"image is not valid base64: {exc}") from None
    if len(raw) > limits.max_bytes:
        raise _bad("image_too_large", f"image is {len(raw)} bytes, over the limit of {limits.max_bytes}")
    try:
        image = Image.open(io.BytesIO(raw), formats=FORMATS)
    except UnidentifiedImageError:
        if raw.startswith(_SIGNATURES):
            raise _bad("invalid_image", "image starts like a PNG or JPEG file but its header is corrupt") from None
        raise _bad("unsupported_image_format", "image is not a PNG or JPEG file") from None
    except Image.DecompressionBombError:
        raise _bad("image_too_large", f"image has over {limits.max_pixels} pixels") from None
    except Exception as exc:  # PIL raises a variety of errors on malformed headers
        raise _bad("invalid_image", f"image header could not be read: {exc}") from None
    width, height = image.size
    if width < 1 or height < 1:
        raise _bad("invalid_image", f"image has no pixels ({width}x{height})")
    if width * height > limits.max_pixels:
        raise _bad("image_too_large", f"image is {width}x{height} pixels, over the limit of {limits.max_pixels}")
    try:
        image.load()
        return image.convert("RGB")
    except Exception as exc:  # truncated or corrupt pixel data
        raise _bad("invalid_image", f"image could not be decoded ({image.format}, {width}x{height}): {exc}") from None
