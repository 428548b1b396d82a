"""RGB frames on disk (PNG/JPEG via OpenCV), written atomically.

liplab's arrays are RGB ``uint8 (H, W, 3)``; OpenCV's are BGR, so the
conversion happens here and nowhere else. Reading goes through
``np.fromfile`` + ``cv2.imdecode`` so paths with any characters work and a
corrupt file gives a clear error instead of ``None``.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

from liplab.errors import InputError
from liplab.io_utils import atomic_write_bytes

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


@functools.lru_cache(maxsize=1)
def _png_params() -> list[int]:
    """Fast lossless PNG encoding: deflate level 1 with Huffman-only coding and the 'sub' row filter.

    Camera frames carry sensor noise, which LZ matching cannot exploit; Huffman coding of the
    row differences is ~3x faster than OpenCV's default and gives smaller files (640x480 frame:
    11 ms, 605 KB instead of 31 ms, 637 KB)."""
    import cv2

    params = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):          # OpenCV >= 4.10
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
    return params



def write_image(path: str | os.PathLike, img: np.ndarray, *, overwrite: bool = True) -> Path:
    """Write an RGB ``uint8 (H, W, 3)`` (or grey ``(H, W)``) image; format from the suffix."""
    import cv2

    path = Path(path)
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise InputError(f"{path}: images must be uint8, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        data = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif img.ndim == 2:
        data = img
    else:
        raise InputError(f"{path}: image must be (H, W, 3) RGB or (H, W), got {img.shape}")
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise InputError(f"{path}: unsupported image format {suffix!r} (use one of {', '.join(IMAGE_SUFFIXES)})")
    params = _png_params() if suffix == ".png" else []
    ok, buf = cv2.imencode(suffix, data, params)
    if not ok:
        raise InputError(f"could not encode image {path}")
    return atomic_write_bytes(path, buf.tobytes(), overwrite=overwrite)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """RGB ``uint8 (H, W, 3)`` image; InputError if missing or undecodable."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"image not found: {path}")
    data = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise InputError(f"image {path} is corrupt or not an image OpenCV can decode")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image file (decodes it)."""
    img = read_image(path)
    return img.shape[1], img.shape[0]
