"""The compiled border follower (``perception.contours``) against OpenCV's ``threshold`` + ``findContours``
(``RETR_CCOMP``, ``CHAIN_APPROX_NONE``): the same points in the same order and the same hierarchy, on random images
and on the real photographs of ``../shared/data/whycon-real/``."""

import cv2
import numpy as np
import pytest
from test_real_images import DATA as REAL  # where the real photographs are (beside the checkout, or named)

from mavswarm.perception.contours import find_contours, segment


def opencv(gray, thr, win=None):
    h, w = gray.shape
    x0, y0, x1, y1 = win or (0, 0, w, h)
    _, dark = cv2.threshold(gray[y0:y1, x0:x1], thr, 255, cv2.THRESH_BINARY_INV)
    contours, hier = cv2.findContours(dark, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hier is None:
        return np.zeros((0, 2), np.int32), np.zeros(1, np.int64), np.zeros((0, 4), np.int32)
    starts = np.zeros(len(contours) + 1, np.int64)
    starts[1:] = np.cumsum([len(c) for c in contours])
    return np.concatenate(contours).reshape(-1, 2), starts, hier[0]


def assert_same(a, b):
    for x, y in zip(a, b):
        assert x.shape == y.shape and (x == y).all()


def test_random_images_give_opencvs_contours():
    rng = np.random.default_rng(1)
    for k in range(1500):
        h, w = rng.integers(1, 40, 2)
        g = (rng.random((h, w)) * 255).astype(np.uint8)
        if k % 3 == 0:
            g = cv2.GaussianBlur(g, (3, 3), 1)
        thr = float(rng.integers(0, 256)) + (0.5 if k % 2 else 0.0)
        assert_same(opencv(g, thr), find_contours(g, thr))


def test_windows_give_each_windows_contours():
    rng = np.random.default_rng(2)
    g = cv2.GaussianBlur((rng.random((200, 300)) * 255).astype(np.uint8), (5, 5), 2)
    wins = []
    for _ in range(60):
        x0, y0 = int(rng.integers(0, 290)), int(rng.integers(0, 190))
        wins.append((x0, y0, min(300, x0 + int(rng.integers(2, 90))), min(200, y0 + int(rng.integers(2, 90)))))
    thrs = rng.integers(60, 200, len(wins)) + 0.3
    pts, starts, hier, first = segment(g, np.array(wins, np.int64), thrs)
    for i, (win, t) in enumerate(zip(wins, thrs)):
        c0, c1 = first[i], first[i + 1]
        assert_same(opencv(g, t, win), (pts[starts[c0]:starts[c1]], starts[c0:c1 + 1] - starts[c0], hier[c0:c1]))


@pytest.mark.skipif(not REAL.is_dir(), reason="no real photographs")
def test_real_photographs_give_opencvs_contours():
    files = sorted(REAL.glob("*.jpg")) + sorted(REAL.glob("*.png"))
    assert files
    for f in files:
        g = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        for t in (40, 97.3, 128, 200):
            assert_same(opencv(g, t), find_contours(g, t))
