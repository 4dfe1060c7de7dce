"""The top edge of a step, where the upper surface's rings end (the surface stage's step
refinement; vfd_hal/fusion/triangulation.py, docs/light.md).

The surface stage separates the crossings of a step into an upper and a lower plane. Its
first line runs through the midpoints between the last crossing of one plane and the first
of the other on each ray: with rings d px apart these sit up to d/2 off the edge, and on the
lower side's shadow (or occluded band) side by half its width. The upper surface, though, is
seen and lit right up to its edge (nothing stands above it), so each of its ring arcs *ends
on the edge*. Each ring's curve on the upper plane (its cone cut by the plane, projected) is
walked across a band around the first line, from the upper side, sampling the image; where
the stripe falls to half way between its level and the dark beyond, the curve meets the
edge, to a fraction of a pixel. The curve comes from the geometry, not from the radial rays,
so it reaches the edge also where the rays run along the baseline and say nothing of depth.
A ring that does not go dark there (the lower side's stripe overlaps it: a step of less than
a stripe width) gives no end point.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from vfd_hal.fusion import ring_kernels as rk


def axis_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing the unit axis a to a right-handed frame."""
    ax, ay, az = map(float, a)
    # e1 = a × (y or x axis), normalised; e2 = a × e1
    e1 = np.array([-az, 0.0, ax]) if abs(ay) < 0.9 else np.array([0.0, az, -ay])
    e1 /= np.sqrt(e1 @ e1)
    e2 = np.array([ay * e1[2] - az * e1[1], az * e1[0] - ax * e1[2], ax * e1[1] - ay * e1[0]])
    return e1, e2


@lru_cache(maxsize=16)
def _basis(a: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    return axis_basis(np.asarray(a))          # shared: ring_ends only reads them


def upper_ring_ends(smooth: np.ndarray, K: np.ndarray, apex: np.ndarray, axis: np.ndarray,
                    half_angles_rad: np.ndarray, plane: tuple[np.ndarray, float],
                    line_point: np.ndarray, line_dir: np.ndarray, upper_sign: float,
                    band_px: float, search_px: float, threshold: float, background: float
                    ) -> np.ndarray:
    """End points (M, 2) of the rings of `plane` (n·x = c, camera frame) near the first
    line (point, unit direction): walks from the side `upper_sign` (the sign of the upper
    points' signed distance to the line, normal (−d_y, d_x)) across ±band_px; ends within
    search_px of the line are kept. `threshold`: the stripes' binarisation level,
    `background`: the image's background grey level."""
    a = np.asarray(axis, dtype=np.float64)
    e1, e2 = _basis(tuple(map(float, a)))
    return rk.ring_ends(np.ascontiguousarray(smooth), np.asarray(K, dtype=np.float64),
                        np.asarray(apex, dtype=np.float64), a, e1, e2,
                        np.asarray(half_angles_rad, dtype=np.float64),
                        np.asarray(plane[0], dtype=np.float64), float(plane[1]),
                        np.asarray(line_point, dtype=np.float64),
                        np.asarray(line_dir, dtype=np.float64), float(band_px),
                        float(search_px), float(threshold), float(background),
                        float(upper_sign))
