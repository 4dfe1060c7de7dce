"""The marks' blob labelling (vfd_hal.control.features) against scipy.ndimage's, an
independent 8-connected labelling: the same blobs (area, centroid) whatever the image size,
including sizes where 16-bit labels could not number every possible component."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from vfd_hal.control.features import dark_blobs, extract_marks


def _oracle(gray: np.ndarray, threshold: int, min_area: int, border_px: int):
    mask = gray < threshold
    labels, n = ndimage.label(mask, structure=np.ones((3, 3)))
    h, w = gray.shape
    out = []
    for i, sl in enumerate(ndimage.find_objects(labels), start=1):
        ys, xs = np.nonzero(labels[sl] == i)
        area = ys.size
        y0, x0 = sl[0].start, sl[1].start
        if not (min_area <= area <= (h * w) // 20):
            continue
        if x0 < border_px or y0 < border_px or sl[1].stop > w - border_px \
                or sl[0].stop > h - border_px:
            continue
        out.append((area, np.array([xs.mean() + x0, ys.mean() + y0])))
    return out


@pytest.mark.parametrize("shape", [(240, 320), (582, 752)])
def test_blobs_match_an_independent_labelling(shape) -> None:
    rng = np.random.default_rng(5)
    gray = np.full(shape, 200, np.uint8)
    gray[rng.random(shape) < 0.08] = 10  # hundreds of speckles and small clusters
    got = dark_blobs(gray, 32, min_area=1, bridge_px=1)
    ref = _oracle(gray, 32, 1, 1)
    assert len(got) == len(ref) > 500
    key = lambda b: (b[0], round(float(b[1][0]), 6), round(float(b[1][1]), 6))  # noqa: E731
    assert sorted(map(key, got)) == sorted(map(key, ref))
    assert [a for a, _ in got] == sorted((a for a, _ in got), reverse=True)  # largest first


def test_as_many_components_as_an_image_can_hold() -> None:
    """Isolated pixels on every other row and column: the most 8-connected components an
    image holds (90 000 at 600×600: more than 16-bit labels can number)."""
    for shape in ((240, 320), (600, 600)):
        gray = np.full(shape, 255, np.uint8)
        gray[::2, ::2] = 0
        blobs = dark_blobs(gray, 32, min_area=1, border_px=0, bridge_px=1)
        assert len(blobs) == (shape[0] // 2) * (shape[1] // 2)
        cents = np.array([c for _, c in blobs])
        assert cents[:, 0].max() == shape[1] - 2 and cents[:, 1].max() == shape[0] - 2


def test_four_marks_found_and_ordered_through_a_laser_stripe() -> None:
    gray = np.full((240, 320), 180, np.uint8)
    centres = [(60, 50), (250, 60), (240, 190), (70, 180)]
    for x, y in centres:
        gray[y - 8:y + 9, x - 8:x + 9] = 20
    gray[:, 58:61] = 255  # a bright ring stripe through the first mark (3 px < bridge 5)
    s = extract_marks(gray)
    assert s is not None
    np.testing.assert_allclose(s, np.array(centres, float), atol=0.05)
    gray[10:20, 150:160] = 20  # a fifth blob as large as the marks: ambiguous
    gray[5:25, 145:165] = 20
    assert extract_marks(gray) is None
