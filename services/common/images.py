"""The one image codec: numpy RGB arrays <-> base64 PNG payloads.

Arrays are ``(height, width, 3)`` ``uint8`` RGB. Encoding is deterministic (fixed
zlib level, no metadata chunks), so the same pixels always give the same bytes and
payloads can be hashed or compared. Decoding checks everything a client can get
wrong and says what was expected.
"""

from __future__ import annotations

import base64
import binascii
import io
import struct
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
from PIL import Image

from .schemas import ImagePayload

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# zlib level 1: several times faster than the default 6 on rendered frames, and the
# output is still lossless and deterministic. Changing it changes the bytes.
PNG_COMPRESS_LEVEL = 1
# 1024 x 1024 is the largest image_size any request may ask for.
DEFAULT_MAX_PIXELS = 1024 * 1024
# Modes a decoded PNG may have; anything else is rejected.
ACCEPTED_MODES = ("RGB", "RGBA", "L")


class ImageError(ValueError):
    """An image payload or array that cannot be used; the message says why."""


def _check_array(array: Any) -> np.ndarray:
    if not isinstance(array, np.ndarray):
        raise ImageError(f"expected a numpy array of shape (height, width, 3), got {type(array).__name__}")
    if array.ndim != 3 or array.shape[2] != 3:
        raise ImageError(f"expected an RGB array of shape (height, width, 3), got shape {tuple(array.shape)}")
    if array.dtype != np.uint8:
        raise ImageError(f"expected dtype uint8, got {array.dtype}")
    if array.shape[0] < 1 or array.shape[1] < 1:
        raise ImageError(f"expected a non-empty image, got shape {tuple(array.shape)}")
    return np.ascontiguousarray(array)


def image_to_png_bytes(array: np.ndarray) -> bytes:
    """PNG bytes of an ``(H, W, 3)`` uint8 RGB array (deterministic: no metadata)."""
    arr = _check_array(array)
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG", compress_level=PNG_COMPRESS_LEVEL, optimize=False)
    return buf.getvalue()


def encode_image(array: np.ndarray) -> ImagePayload:
    """Encode an ``(H, W, 3)`` uint8 RGB array as a PNG :class:`ImagePayload`."""
    arr = _check_array(array)
    data = base64.b64encode(image_to_png_bytes(arr)).decode("ascii")
    return ImagePayload(format="png", data=data, width=int(arr.shape[1]), height=int(arr.shape[0]))


def png_size(png: bytes) -> tuple[int, int]:
    """``(width, height)`` read from a PNG's IHDR chunk, without decoding pixels."""
    if not png.startswith(PNG_SIGNATURE):
        raise ImageError("not a PNG: the data does not start with the PNG signature")
    if len(png) < 24 or png[12:16] != b"IHDR":
        raise ImageError("not a valid PNG: missing IHDR header")
    width, height = struct.unpack(">II", png[16:24])
    return int(width), int(height)


def png_bytes_to_image(
    png: bytes,
    *,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    expected_size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Decode PNG bytes to an ``(H, W, 3)`` uint8 RGB array.

    RGB is taken as is, RGBA loses its alpha, L (grey) is expanded to RGB; other
    modes are rejected. ``expected_size`` is ``(width, height)``.
    """
    width, height = png_size(png)
    if width * height > max_pixels:
        raise ImageError(f"image too large: {width}x{height} = {width * height} pixels, at most {max_pixels} allowed")
    if expected_size is not None and (width, height) != tuple(expected_size):
        ew, eh = expected_size
        raise ImageError(f"image is {width}x{height} (width x height), expected {ew}x{eh}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(png), formats=["PNG"]) as img:
                img.load()
                mode = img.mode
                if mode not in ACCEPTED_MODES:
                    raise ImageError(
                        f"unsupported PNG colour mode {mode!r}: expected one of {', '.join(ACCEPTED_MODES)}"
                    )
                rgb = img if mode == "RGB" else img.convert("RGB")
                arr = np.array(rgb, dtype=np.uint8)
    except ImageError:
        raise
    except Exception as exc:  # PIL raises many types for corrupt data
        raise ImageError(f"corrupt PNG data: {exc}") from exc
    if arr.shape != (height, width, 3):
        raise ImageError(f"decoded PNG has shape {arr.shape}, expected ({height}, {width}, 3)")
    return arr


def _as_payload(payload: ImagePayload | Mapping[str, Any]) -> ImagePayload:
    if isinstance(payload, ImagePayload):
        return payload
    if not isinstance(payload, Mapping):
        raise ImageError(f"expected an image payload object, got {type(payload).__name__}")
    fmt = payload.get("format", "png")
    if fmt != "png":
        raise ImageError(f"unsupported image format {fmt!r}: expected 'png'")
    missing = [k for k in ("data", "width", "height") if k not in payload]
    if missing:
        raise ImageError(f"image payload is missing {', '.join(missing)}: expected format, data, width, height")
    try:
        return ImagePayload.model_validate(dict(payload))
    except Exception as exc:
        raise ImageError(f"invalid image payload: {exc}") from exc


def decode_image(
    payload: ImagePayload | Mapping[str, Any],
    expected_size: tuple[int, int] | None = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> np.ndarray:
    """Decode an image payload to an ``(H, W, 3)`` uint8 RGB array.

    ``expected_size`` is ``(width, height)``; ``max_pixels`` bounds width x height
    (checked on the declared size before decoding, and on the PNG header).
    Raises :class:`ImageError` for a wrong format, invalid base64, data that is not
    a PNG, a declared width/height that does not match the PNG, an unsupported
    colour mode, or an image that is too large.
    """
    p = _as_payload(payload)
    if p.format != "png":
        raise ImageError(f"unsupported image format {p.format!r}: expected 'png'")
    if p.width * p.height > max_pixels:
        raise ImageError(
            f"image too large: declared {p.width}x{p.height} = {p.width * p.height} pixels, "
            f"at most {max_pixels} allowed"
        )
    if expected_size is not None and (p.width, p.height) != tuple(expected_size):
        ew, eh = expected_size
        raise ImageError(f"image is declared {p.width}x{p.height} (width x height), expected {ew}x{eh}")
    # A PNG is never much larger than its raw pixels (RGBA, plus per-row and chunk
    # overhead), so data far beyond the declared size is refused before decoding.
    max_chars = (p.width * p.height * 4 + p.height + 65536) * 4 // 3 + 4
    if len(p.data) > max_chars:
        raise ImageError(f"image data too large: {len(p.data)} base64 characters, at most {max_chars} allowed")
    try:
        png = base64.b64decode(p.data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ImageError(f"invalid base64 in image data: {exc}") from exc
    if not png.startswith(PNG_SIGNATURE):
        raise ImageError("not a PNG: the decoded data does not start with the PNG signature (expected format 'png')")
    width, height = png_size(png)
    if (width, height) != (p.width, p.height):
        raise ImageError(
            f"declared size {p.width}x{p.height} does not match the PNG's {width}x{height} (width x height)"
        )
    return png_bytes_to_image(png, max_pixels=max_pixels)


def payload_to_png_bytes(payload: ImagePayload) -> bytes:
    """The PNG bytes a payload carries (validated as :func:`decode_image` does)."""
    decode_image(payload)
    return base64.b64decode(payload.data)


def png_bytes_to_payload(png: bytes) -> ImagePayload:
    """Wrap PNG bytes as a payload (size read from the PNG header)."""
    width, height = png_size(png)
    return ImagePayload(format="png", data=base64.b64encode(png).decode("ascii"), width=width, height=height)


DATA_URL_PREFIX = "data:image/png;base64,"


def payload_to_data_url(payload: ImagePayload) -> str:
    """An ``image_url`` data URL (as OpenAI chat messages carry images)."""
    return DATA_URL_PREFIX + payload.data


def data_url_to_payload(url: str) -> ImagePayload:
    """The payload of a ``data:image/png;base64,...`` URL (size read from the PNG header)."""
    if not url.startswith("data:"):
        raise ImageError(f"expected a data URL 'data:image/png;base64,...', got {url[:40]!r}")
    header, sep, data = url.partition(",")
    if not sep or header.lower() != DATA_URL_PREFIX[:-1]:
        raise ImageError(f"unsupported data URL header {header[:40]!r}: expected 'data:image/png;base64'")
    try:
        png = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ImageError(f"invalid base64 in data URL: {exc}") from exc
    width, height = png_size(png)
    return ImagePayload(format="png", data=data, width=width, height=height)


__all__ = [
    "payload_to_png_bytes",
    "png_bytes_to_payload",
    "ACCEPTED_MODES",
    "DEFAULT_MAX_PIXELS",
    "PNG_COMPRESS_LEVEL",
    "PNG_SIGNATURE",
    "ImageError",
    "data_url_to_payload",
    "decode_image",
    "encode_image",
    "image_to_png_bytes",
    "payload_to_data_url",
    "png_bytes_to_image",
    "png_size",
]
