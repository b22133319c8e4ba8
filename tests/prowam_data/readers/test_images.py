from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from prowam_data.readers import (
    ImageDecodeError,
    ImageRecord,
    ReaderError,
    decode_image,
    resize_image,
)


def _compressed(img_rgb: np.ndarray, ext: str) -> ImageRecord:
    ok, buf = cv2.imencode(ext, cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return ImageRecord("/cam", 42, None, ext.strip(".").replace("jpg", "jpeg"), 0, 0, 0, buf.tobytes())


def test_png_roundtrip_is_exact_rgb() -> None:
    img = np.random.default_rng(0).integers(0, 255, (5, 7, 3), dtype=np.uint8)
    out = decode_image(_compressed(img, ".png"))
    assert out.dtype == np.uint8 and out.shape == (5, 7, 3)
    np.testing.assert_array_equal(out, img)


def test_jpeg_decodes_to_rgb() -> None:
    img = np.zeros((16, 16, 3), np.uint8)
    img[..., 0] = 255  # pure red
    out = decode_image(_compressed(img, ".jpg"))
    assert out.shape == (16, 16, 3)
    assert out[..., 0].min() > 200 and out[..., 2].max() < 60


@given(
    encoding=st.sampled_from(["rgb8", "bgr8", "rgba8", "bgra8", "mono8"]),
    h=st.integers(1, 6),
    w=st.integers(1, 6),
    pad=st.integers(0, 3),
    seed=st.integers(0, 2**16),
)
def test_raw_encodings_with_row_padding(encoding: str, h: int, w: int, pad: int, seed: int) -> None:
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}[encoding]
    rgb = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    if encoding == "mono8":
        rgb[..., 1] = rgb[..., 2] = rgb[..., 0]
    pixels = {
        "rgb8": rgb,
        "bgr8": rgb[..., ::-1],
        "rgba8": np.dstack([rgb, np.full((h, w), 9, np.uint8)]),
        "bgra8": np.dstack([rgb[..., ::-1], np.full((h, w), 9, np.uint8)]),
        "mono8": rgb[..., :1],
    }[encoding]
    step = w * channels + pad
    rows = np.zeros((h, step), np.uint8)
    rows[:, : w * channels] = pixels.reshape(h, -1)
    rec = ImageRecord("/raw", 1, None, encoding, w, h, step, rows.tobytes())
    np.testing.assert_array_equal(decode_image(rec), rgb)


def test_corrupt_jpeg_names_topic_and_time() -> None:
    rec = ImageRecord("/cam", 42, None, "jpeg", 0, 0, 0, b"\xff\xd8 definitely not a jpeg")
    with pytest.raises(ImageDecodeError, match=r"ep1\.bag: /cam at t_ns=42: corrupt jpeg data"):
        decode_image(rec, "ep1.bag")
    with pytest.raises(ReaderError, match="empty png data"):
        decode_image(rec._replace(encoding="png", data=b""))


def test_raw_image_with_wrong_length() -> None:
    rec = ImageRecord("/raw", 7, None, "rgb8", 2, 2, 6, bytes(11))
    with pytest.raises(ImageDecodeError, match=r"/raw at t_ns=7: data is 11 bytes, expected .*= 12"):
        decode_image(rec)
    with pytest.raises(ImageDecodeError, match="bad rgb8 geometry"):
        decode_image(rec._replace(step=5, data=bytes(10)))
    with pytest.raises(ImageDecodeError, match="unsupported image encoding 'yuv422'"):
        decode_image(rec._replace(encoding="yuv422"))


def test_resize_shrinks_and_grows() -> None:
    img = np.full((40, 60, 3), 100, np.uint8)
    assert resize_image(img, 30, 20).shape == (20, 30, 3)
    assert resize_image(img, 120, 80).shape == (80, 120, 3)
    assert resize_image(img, 60, 40) is img
    np.testing.assert_array_equal(resize_image(img, 30, 20), 100)
