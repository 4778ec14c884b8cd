from __future__ import annotations

import base64
import io

import numpy as np
import pytest
from PIL import Image

from services.common.images import (
    ImageError,
    data_url_to_payload,
    decode_image,
    encode_image,
    image_to_png_bytes,
    payload_to_data_url,
    png_bytes_to_image,
    png_size,
)
from services.common.schemas import ImagePayload


def make_image(height: int = 24, width: int = 32, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(height, width, 3), dtype=np.uint8)


def pil_payload(img: Image.Image) -> ImagePayload:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return ImagePayload(data=base64.b64encode(buf.getvalue()).decode(), width=img.width, height=img.height)


def test_round_trip_exact() -> None:
    arr = make_image()
    payload = encode_image(arr)
    assert payload.format == "png"
    assert (payload.width, payload.height) == (32, 24)
    out = decode_image(payload)
    assert out.dtype == np.uint8 and out.shape == (24, 32, 3)
    np.testing.assert_array_equal(out, arr)
    np.testing.assert_array_equal(decode_image(payload.model_dump()), arr)
    np.testing.assert_array_equal(decode_image(payload, expected_size=(32, 24)), arr)


def test_deterministic_bytes() -> None:
    arr = make_image(seed=3)
    a, b = encode_image(arr), encode_image(arr.copy())
    assert a.data == b.data
    png = image_to_png_bytes(arr)
    assert base64.b64decode(a.data) == png
    # no metadata chunks: only IHDR, IDAT and IEND
    chunks, pos = [], 8
    while pos < len(png):
        length = int.from_bytes(png[pos : pos + 4], "big")
        chunks.append(png[pos + 4 : pos + 8])
        pos += 12 + length
    assert set(chunks) == {b"IHDR", b"IDAT", b"IEND"}


def test_non_contiguous_array_encodes() -> None:
    arr = make_image(20, 20)[:, ::-1]
    np.testing.assert_array_equal(decode_image(encode_image(arr)), arr)


@pytest.mark.parametrize(
    "arr, match",
    [
        (np.zeros((4, 4), np.uint8), "shape"),
        (np.zeros((4, 4, 4), np.uint8), "shape"),
        (np.zeros((4, 4, 3), np.float32), "uint8"),
        (np.zeros((0, 4, 3), np.uint8), "non-empty"),
        ([[[0, 0, 0]]], "numpy array"),
    ],
)
def test_encode_rejects_bad_arrays(arr, match: str) -> None:
    with pytest.raises(ImageError, match=match):
        encode_image(arr)


def test_wrong_format() -> None:
    payload = encode_image(make_image()).model_dump()
    payload["format"] = "jpeg"
    with pytest.raises(ImageError, match="expected 'png'"):
        decode_image(payload)


def test_invalid_base64() -> None:
    payload = encode_image(make_image()).model_copy(update={"data": "not base64!!"})
    with pytest.raises(ImageError, match="invalid base64"):
        decode_image(payload)


def test_not_a_png() -> None:
    buf = io.BytesIO()
    Image.fromarray(make_image()).save(buf, format="JPEG")
    payload = ImagePayload(data=base64.b64encode(buf.getvalue()).decode(), width=32, height=24)
    with pytest.raises(ImageError, match="not a PNG"):
        decode_image(payload)


def test_declared_size_mismatch() -> None:
    payload = encode_image(make_image()).model_copy(update={"width": 33})
    with pytest.raises(ImageError, match="declared size 33x24 does not match the PNG's 32x24"):
        decode_image(payload)


def test_expected_size_mismatch() -> None:
    payload = encode_image(make_image())
    with pytest.raises(ImageError, match="expected 64x64"):
        decode_image(payload, expected_size=(64, 64))


def test_too_large() -> None:
    payload = encode_image(make_image(40, 40))
    with pytest.raises(ImageError, match="too large"):
        decode_image(payload, max_pixels=1000)
    # a lying declared size does not get past the PNG header check either
    small = payload.model_copy(update={"width": 10, "height": 10})
    with pytest.raises(ImageError):
        decode_image(small, max_pixels=1000)
    with pytest.raises(ImageError, match="too large"):
        png_bytes_to_image(image_to_png_bytes(make_image(40, 40)), max_pixels=1000)


def test_huge_data_rejected_before_decoding() -> None:
    payload = ImagePayload(data="A" * 200_000, width=16, height=16)
    with pytest.raises(ImageError, match="image data too large"):
        decode_image(payload)


def test_corrupt_png() -> None:
    png = image_to_png_bytes(make_image())
    broken = png[:40] + bytes(len(png) - 40)
    payload = ImagePayload(data=base64.b64encode(broken).decode(), width=32, height=24)
    with pytest.raises(ImageError, match="corrupt PNG"):
        decode_image(payload)


def test_rgba_drops_alpha() -> None:
    rgba = np.dstack([make_image(), np.full((24, 32), 7, np.uint8)])
    out = decode_image(pil_payload(Image.fromarray(rgba)))
    np.testing.assert_array_equal(out, rgba[..., :3])


def test_grey_expands() -> None:
    grey = make_image()[..., 0]
    out = decode_image(pil_payload(Image.fromarray(grey)))
    assert out.shape == (24, 32, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], grey)


@pytest.mark.parametrize("mode", ["P", "LA", "1", "I;16"])
def test_other_modes_rejected(mode: str) -> None:
    img = Image.fromarray(make_image()).convert(mode) if mode != "I;16" else Image.new("I;16", (32, 24))
    with pytest.raises(ImageError, match="unsupported PNG colour mode"):
        decode_image(pil_payload(img))


def test_missing_fields() -> None:
    with pytest.raises(ImageError, match="missing data"):
        decode_image({"format": "png", "width": 1, "height": 1})
    with pytest.raises(ImageError, match="image payload object"):
        decode_image("abc")  # type: ignore[arg-type]


def test_png_size() -> None:
    assert png_size(image_to_png_bytes(make_image(5, 7))) == (7, 5)
    with pytest.raises(ImageError, match="not a PNG"):
        png_size(b"GIF89a....")


def test_data_url_round_trip() -> None:
    payload = encode_image(make_image())
    url = payload_to_data_url(payload)
    assert url.startswith("data:image/png;base64,")
    assert data_url_to_payload(url) == payload
    with pytest.raises(ImageError, match="data URL"):
        data_url_to_payload("https://example.com/x.png")
    with pytest.raises(ImageError, match="header"):
        data_url_to_payload("data:image/jpeg;base64,AAAA")
