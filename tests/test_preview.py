"""The live view's figures (wocfd/preview.py): the fast forms give numpy's numbers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from wocfd import preview


def images():
    rng = np.random.default_rng(12)
    for _ in range(60):
        h, w = (int(v) for v in rng.integers(1, 50, 2))
        yield rng.integers(0, 256, (h, w), dtype=np.uint8)          # every level
        yield rng.integers(100, 104, (h, w), dtype=np.uint8)        # a few levels
        yield np.full((h, w), int(rng.integers(0, 256)), np.uint8)  # one level
    scene = cv2.GaussianBlur(rng.integers(0, 256, (720, 1280), dtype=np.uint8), (0, 0), 3)
    yield scene
    yield scene[100:400, 200:900]  # a view that is not contiguous


def test_contrast_is_numpys_percentile_spread_exactly():
    for grey in images():
        lo, hi = np.percentile(grey, (2.0, 98.0))
        assert preview.contrast(grey) == float(hi - lo), grey.shape


def test_sharpness_is_the_variance_of_the_laplacian():
    for grey in images():
        expected = float(cv2.Laplacian(grey, cv2.CV_64F).var())
        assert preview.sharpness(grey) == pytest.approx(expected, rel=1e-9, abs=1e-9)
