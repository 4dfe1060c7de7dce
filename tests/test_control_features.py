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


def test_a_mark_on_a_dark_line_to_the_border_is_found_without_the_line() -> None:
    """A step's dark edge line through the image touches one mark (random suite 8484 #6):
    the merged blob reaches the border and is dropped, and a speck between the laser's
    stripes (a fifth of a mark's area) was taken as the fourth mark. The four are of like
    size or not the marks; found again with the thin line opened away, the mark is back."""
    import cv2

    gray = np.full((240, 320), 60, np.uint8)
    centres = [(60, 50), (250, 40), (240, 190), (70, 180)]
    for x, y in centres:
        cv2.circle(gray, (x, y), 11, 15, -1)
    cv2.line(gray, (262, 0), (160, 239), 15, 2)        # the edge line, through mark 2
    gray[150:157, 150:157] = 15                        # a speck
    blobs = dark_blobs(gray)
    assert not any(np.hypot(*(c - (250, 40))) < 3 for _, c in blobs)   # merged, dropped
    s = extract_marks(gray, reference=np.array(centres, float))
    assert s is not None
    np.testing.assert_allclose(s, np.array(centres, float), atol=0.6)
    assert extract_marks(gray, open_px=0) is None      # without the second look: no marks


def test_few_blobs_with_holes_and_nested_ones_match_the_labelling_and_the_statistics() -> None:
    # the path for few components (the marks' frames): rings with a blob in their hole,
    # blobs on the border, specks; against scipy's labelling and, bit for bit, against
    # OpenCV's per-component statistics (the path of noisy images)
    import cv2

    from vfd_hal.control import features

    rng = np.random.default_rng(11)
    for trial in range(40):
        gray = np.full((240, 320), 200, np.uint8)
        for _ in range(rng.integers(3, 12)):
            x, y = int(rng.integers(-5, 320)), int(rng.integers(-5, 240))
            r = int(rng.integers(1, 14))
            if rng.random() < 0.4:          # a ring, and sometimes a blob in its hole
                cv2.circle(gray, (x, y), r + 4, 10, 2)
                if rng.random() < 0.5:
                    cv2.circle(gray, (x, y), max(r - 3, 1), 10, -1)
            else:
                cv2.rectangle(gray, (x, y), (x + r, y + int(rng.integers(1, 12))), 10, -1)
        for bridge in (1, 5):
            got = dark_blobs(gray, 32, min_area=3, bridge_px=bridge)
            mask = (gray < 32).astype(np.uint8)
            if bridge > 1:
                mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((bridge, bridge), np.uint8))
            stats = features._blobs_from_stats(mask, 3, (240 * 320) // 20, 1)
            assert len(got) == len(stats), trial
            for (a, c), (b, d) in zip(got, stats, strict=True):
                assert a == b and np.array_equal(c, d), trial
            if bridge == 1:
                ref = _oracle(gray, 32, 3, 1)
                key = lambda b: (b[0], round(float(b[1][0]), 6), round(float(b[1][1]), 6))  # noqa: E731
                assert sorted(map(key, got)) == sorted(map(key, ref)), trial


def test_a_frames_blobs_are_found_once_for_both_nodes_of_a_process() -> None:
    from vfd_hal.runtime import app_nodes

    gray = np.full((240, 320), 180, np.uint8)
    gray[40:56, 40:56] = 20
    first = app_nodes.frame_blobs(gray, 32)
    assert app_nodes.frame_blobs(gray, 32) is first          # the same frame: found once
    assert app_nodes.frame_blobs(gray, 60) is not first      # another threshold: again
    other = gray.copy()                                      # equal pixels, another frame
    other[100:110, 200:210] = 20
    got = app_nodes.frame_blobs(other, 32)
    want = dark_blobs(other, 32)
    assert [a for a, _ in got] == [a for a, _ in want] == [256, 100]
    assert all(np.array_equal(c, d) for (_, c), (_, d) in zip(got, want, strict=True))
    del other, got                                           # a freed frame never matches
    fresh = np.full((240, 320), 180, np.uint8)
    assert app_nodes.frame_blobs(fresh, 32) == []
