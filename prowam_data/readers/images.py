"""Decode ImageRecords to RGB arrays, lazily (only the images a frame grid picks)."""

from __future__ import annotations

import cv2
import numpy as np

from prowam_data.readers.errors import ReaderError
from prowam_data.readers.records import ImageRecord

_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}


class ImageDecodeError(ReaderError):
    """An image's bytes do not decode to the picture its record describes."""


def decode_image(rec: ImageRecord, path_hint: str = "") -> np.ndarray:
    """RGB uint8 (H, W, 3): mono8 expanded to 3 channels, alpha dropped."""

    def fail(problem: str) -> ImageDecodeError:
        where = f"{path_hint}: " if path_hint else ""
        return ImageDecodeError(f"{where}{rec.topic} at t_ns={rec.t_ns}: {problem}")

    if rec.encoding in ("jpeg", "png"):
        if not rec.data:
            raise fail(f"empty {rec.encoding} data")
        bgr = cv2.imdecode(np.frombuffer(rec.data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise fail(f"corrupt {rec.encoding} data ({len(rec.data)} bytes)")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    channels = _CHANNELS.get(rec.encoding)
    if channels is None:
        raise fail(f"unsupported image encoding {rec.encoding!r}")
    h, w, step = rec.height, rec.width, rec.step
    if h <= 0 or w <= 0 or step < w * channels:
        raise fail(f"bad {rec.encoding} geometry: {w}x{h}, step {step}")
    if len(rec.data) != h * step:
        raise fail(f"data is {len(rec.data)} bytes, expected height*step = {h}*{step} = {h * step}")
    pixels = np.frombuffer(rec.data, np.uint8).reshape(h, step)[:, : w * channels]
    pixels = pixels.reshape(h, w, channels)
    if rec.encoding == "mono8":
        return np.repeat(pixels, 3, axis=2)
    order = [2, 1, 0] if rec.encoding.startswith("bgr") else [0, 1, 2]
    return np.ascontiguousarray(pixels[:, :, order])


def resize_image(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize to (height, width); INTER_AREA when shrinking, INTER_LINEAR when growing."""
    if img.shape[1] == width and img.shape[0] == height:
        return img
    shrinking = width * height < img.shape[0] * img.shape[1]
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
