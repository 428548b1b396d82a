"""RGB image files (liplab.dataset.images)."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.dataset.images import read_image, write_image
from liplab.errors import InputError


def test_png_round_trip_rgb_order(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (17, 23, 3), dtype=np.uint8)
    img[0, 0] = [255, 0, 0]  # pure red stays red (no BGR mix-up)
    write_image(tmp_path / "a.png", img)
    back = read_image(tmp_path / "a.png")
    assert back.dtype == np.uint8 and np.array_equal(back, img)
    import cv2

    assert list(cv2.imread(str(tmp_path / "a.png"))[0, 0]) == [0, 0, 255]  # on disk it is BGR as usual


def test_image_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_image(tmp_path / "none.png")
    (tmp_path / "bad.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(InputError, match="corrupt"):
        read_image(tmp_path / "bad.png")
    with pytest.raises(InputError, match="uint8"):
        write_image(tmp_path / "f.png", np.zeros((4, 4, 3), np.float32))
    with pytest.raises(InputError, match="unsupported"):
        write_image(tmp_path / "f.xyz", np.zeros((4, 4, 3), np.uint8))
