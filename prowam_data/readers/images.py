"""Decode ImageRecords to RGB arrays, lazily (only the images a frame grid picks)."""

from __future__ import annotations

import cv2
import numpy as np

from prowam_data.readers.errors import ReaderError, brief
from prowam_data.readers.records import ImageRecord

# ALOHA's recorder JPEG-encodes its RGB arrays with cv2.imencode (which takes them for BGR) and ACT
# reads them back with cv2.imdecode: such images decode to the arrays as recorded, channels unswapped.
CV2_JPEG = "cv2jpeg"
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
# OpenCV allocates the picture a JPEG / PNG header declares before decoding it (up to 2**30
# pixels), so a few corrupt bytes could claim gigabytes; larger than this is refused.
MAX_PIXELS = 1 << 26  # 67 Mpx, e.g. 8192 x 8192
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def declared_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's SOF header; None when not found."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] != b"\xff\xd8":
        return None
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # no length field
            pos += 2
            continue
        if marker in _JPEG_SOF and pos + 9 <= len(data):
            return int.from_bytes(data[pos + 7 : pos + 9], "big"), int.from_bytes(data[pos + 5 : pos + 7], "big")
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no frame header before
            return None
        pos += 2 + int.from_bytes(data[pos + 2 : pos + 4], "big")
    return None


class ImageDecodeError(ReaderError):
    """An image's bytes do not decode to the picture its record describes."""


def decode_image(rec: ImageRecord, path_hint: str = "") -> np.ndarray:
    """RGB uint8 (H, W, 3): mono8 expanded to 3 channels, alpha dropped."""

    def fail(problem: str) -> ImageDecodeError:
        where = f"{path_hint}: " if path_hint else ""
        return ImageDecodeError(f"{where}{rec.topic} at t_ns={rec.t_ns}: {problem}")

    if rec.encoding in ("jpeg", "png", CV2_JPEG):
        if not rec.data:
            raise fail(f"empty {rec.encoding} data")
        size = declared_size(rec.data)
        if size is not None and size[0] * size[1] > MAX_PIXELS:
            raise fail(f"{rec.encoding} header declares {size[0]}x{size[1]} pixels (more than {MAX_PIXELS})")
        try:
            bgr = cv2.imdecode(np.frombuffer(rec.data, np.uint8), cv2.IMREAD_COLOR)
        except cv2.error as err:  # e.g. a declared size over OpenCV's own limits
            raise fail(f"corrupt {rec.encoding} data ({len(rec.data)} bytes): {brief(err)}") from err
        if bgr is None:
            raise fail(f"corrupt {rec.encoding} data ({len(rec.data)} bytes)")
        if rec.encoding == CV2_JPEG:  # the channels as they were given to cv2.imencode
            return bgr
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
