"""Visual features of the paper's experiment: the centres of gravity of four grey marks.

The marks are darker than the surface; the laser stripes are brighter. A mark is a connected
blob below `threshold` whose area lies in [min_area, max_area]; its feature is the blob's
centroid (image moments m10/m00, m01/m00), in pixels.

A laser ring that crosses a mark paints a bright stripe through it and would cut it in two
(a silent no-op run in issue 8: a 0.05 m mark square put a mark under the rings, the
controller never saw four marks). The dark mask is therefore closed (dilate, then erode)
with a `bridge_px` square before the blobs are labelled: a stripe up to `bridge_px` − 1
pixels wide no longer splits a mark, and the pixels it covered count to the mark, so its
centroid is not pulled away from the stripe either.
"""

from __future__ import annotations

import cv2
import numpy as np


def extract_marks(gray: np.ndarray, threshold: int = 32, min_area: int = 6,
                  max_area: int | None = None, reference: np.ndarray | None = None,
                  border_px: int = 1, bridge_px: int = 5,
                  blobs: list[tuple[int, np.ndarray]] | None = None,
                  min_area_ratio: float = 0.35, open_px: int = 5) -> np.ndarray | None:
    """Centroids (4×2, px) of the four marks, or None if not exactly four are found.

    The marks are the four largest dark blobs, of like size (the smallest at least
    `min_area_ratio` of the largest: one size, seen at about one depth; ≥ 0.49 over the
    randomised suites' frames), with no fifth half as large as the fourth. Where they are not
    (a mark merged with a dark line that reaches the border — a step's edge or shadow — and a
    speck between the laser's stripes taken in its place), the blobs are found again with
    the dark structures thinner than `open_px` removed (a morphological opening), once.

    With `reference` (4×2, e.g. the previous or desired features) the result is ordered to
    match it (nearest assignment over the 24 permutations); without, counter-clockwise
    (in image coordinates) starting from the top-left-most mark. `blobs`: `dark_blobs` of
    this image with these parameters, if the caller has them already.
    """
    keep = blobs if blobs is not None else dark_blobs(gray, threshold, min_area, max_area,
                                                      border_px, bridge_px)
    pts = _four(keep, min_area_ratio)
    if pts is None and open_px > 1 and len(keep) >= 3:
        pts = _four(dark_blobs(gray, threshold, min_area, max_area, border_px, bridge_px,
                               open_px), min_area_ratio)
    if pts is None:
        return None
    return order_like(pts, reference) if reference is not None else order_ccw(pts)


def _four(keep: list[tuple[int, np.ndarray]], min_area_ratio: float) -> np.ndarray | None:
    """The four largest blobs' centroids if they are the marks (see `extract_marks`)."""
    if len(keep) < 4 or keep[3][0] < min_area_ratio * keep[0][0]:
        return None
    if len(keep) > 4 and keep[4][0] > 0.5 * keep[3][0]:
        return None  # ambiguous: a fifth blob as large as the marks
    return np.array([c for _, c in keep[:4]], dtype=np.float64)


def dark_blobs(gray: np.ndarray, threshold: int = 32, min_area: int = 6,
               max_area: int | None = None, border_px: int = 1, bridge_px: int = 5,
               open_px: int = 0) -> list[tuple[int, np.ndarray]]:
    """(area, centroid) of the candidate marks, largest first (see `extract_marks`); with
    `open_px` > 1, dark structures thinner than that are removed first."""
    if gray.ndim != 2:
        raise ValueError("extract_marks needs a single-channel image")
    mask = (gray < threshold).astype(np.uint8)
    if bridge_px > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _square(bridge_px))
    if open_px > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _square(open_px))
    h, w = gray.shape
    max_area = max_area if max_area is not None else (h * w) // 20
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if len(contours) > _FEW_COMPONENTS:  # a noisy image: all statistics in one pass
        return _blobs_from_stats(mask, min_area, max_area, border_px)
    # Few components (the marks, a few specks): the labels without OpenCV's per-component
    # statistics (33 µs on 320×240, with them 126 µs: the stats pass was the cost) and the
    # statistics of the candidates only. Each component's outer border (the top level of
    # findContours' two-level hierarchy, where a component inside another's hole is top
    # level too; both trace 8-connected components) bounds it, and the pixel moments of its
    # label inside that box are its exact area and centroid, as the statistics give them.
    _, labels = cv2.connectedComponentsWithAlgorithm(mask, 8, _label_type(h, w),
                                                     cv2.CCL_SPAGHETTI)
    found = []
    tops = hierarchy[0, :, 3] if hierarchy is not None else ()
    for c, parent in zip(contours, tops, strict=True):
        if parent != -1:
            continue                              # the border of a hole
        x, y, bw, bh = cv2.boundingRect(c)
        if (bw * bh < min_area
                # a mark cut by the border has a biased centroid
                or x < border_px or y < border_px
                or x + bw > w - border_px or y + bh > h - border_px):
            continue
        k = int(labels[c[0, 0, 1], c[0, 0, 0]])
        m = cv2.moments((labels[y:y + bh, x:x + bw] == k).view(np.uint8), True)
        a = m["m00"]
        if min_area <= a <= max_area:
            # sums over the whole image's coordinates (exact integers), then one division
            found.append((int(a), k, np.array([(m["m10"] + x * a) / a, (m["m01"] + y * a) / a])))
    found.sort(key=lambda f: (-f[0], f[1]))       # largest first, ties by label
    return [(a, centroid) for a, _, centroid in found]


_FEW_COMPONENTS = 64  # borders (outer and holes) up to which candidates are measured one by one


def _blobs_from_stats(mask: np.ndarray, min_area: int, max_area: int,
                      border_px: int) -> list[tuple[int, np.ndarray]]:
    h, w = mask.shape
    _, _, stats, centroids = cv2.connectedComponentsWithStatsWithAlgorithm(
        mask, 8, _label_type(h, w), cv2.CCL_SPAGHETTI)
    # vectorised over the components: a noisy image has hundreds of one-pixel ones
    x, y, bw, bh, area = stats[1:].T
    ok = ((area >= min_area) & (area <= max_area)
          & (x >= border_px) & (y >= border_px)
          & (x + bw <= w - border_px) & (y + bh <= h - border_px))
    idx = np.flatnonzero(ok) + 1
    idx = idx[np.argsort(-stats[idx, 4], kind="stable")]  # largest first, ties by label
    return [(int(stats[i, 4]), centroids[i]) for i in idx]


def _label_type(h: int, w: int) -> int:
    """16-bit labels where every possible component fits (8-connected, at most one per 2×2
    cell, plus the background): the same labels and stats as 32-bit ones, and OpenCV's
    Spaghetti labelling is 3× faster with them (320×240: 0.10 against 0.32 ms)."""
    return cv2.CV_16U if -(-h // 2) * -(-w // 2) < 65535 else cv2.CV_32S


_KERNELS: dict[int, np.ndarray] = {}


def _square(n: int) -> np.ndarray:
    k = _KERNELS.get(n)
    if k is None:
        k = _KERNELS[n] = np.ones((n, n), np.uint8)
    return k


def order_ccw(pts: np.ndarray) -> np.ndarray:
    """Order 4 points by angle around their centroid, starting at the top-left one."""
    c = pts.mean(axis=0)
    ang = np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0])
    pts = pts[np.argsort(ang)]
    start = int(np.argmin(pts.sum(axis=1)))
    return np.roll(pts, -start, axis=0)


_PERMS = None


def order_like(pts: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Permute 4 points to minimise the summed squared distance to `reference`."""
    global _PERMS
    if _PERMS is None:
        from itertools import permutations

        _PERMS = np.array(list(permutations(range(4))))
    d = ((pts[_PERMS] - reference[None]) ** 2).sum(axis=(1, 2))
    return pts[_PERMS[int(np.argmin(d))]]
