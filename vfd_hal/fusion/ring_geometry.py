"""What a camera and a ring laser imply in pixels: the scales the structured-light detector
derives its thresholds from, instead of constants tuned to one cell.

From the camera matrix K and the laser (apex o, unit axis a, cone half-angles α_k, camera
frame) at the nominal working depth Z₀ (where the laser axis passes closest to the optical
axis; the cell: its 0.20 m standoff):
- the ring radii r_k (px) of a flat surface at Z₀, facing the camera, around the ring
  centre c (the axis's hit point), and the smallest spacing between neighbouring rings;
- the parallax (px per mm of depth): how far the pattern moves in the image when the
  surface moves 1 mm along the optical axis (f·b/Z² for a baseline b across the view);
- the expected number of stripe pixels (for the automatic threshold).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class RingGeometry:
    depth_m: float                 # nominal working depth Z₀
    centre_px: np.ndarray          # ring centre on a flat surface at Z₀
    radii_px: np.ndarray           # mean image radius of each ring at Z₀
    spacing_px: float              # smallest gap between neighbouring rings
    parallax_px_per_mm: float      # image motion of the ring centre per mm of depth
    depth_per_px_m: float          # 1 / parallax (m per px), the best depth sensitivity

    @property
    def outer_radius_px(self) -> float:
        return float(self.radii_px[-1])

    def stripe_pixels(self, width_px: float | None = None) -> float:
        """Expected count of lit pixels: the rings' circumferences × a stripe width
        (default: a third of the ring spacing, at least 1.5 px)."""
        w = max(1.5, self.spacing_px / 3.0) if width_px is None else width_px
        return float(2.0 * np.pi * self.radii_px.sum() * w)


def _closest_depth(o: np.ndarray, a: np.ndarray) -> float:
    """Depth (camera z) of the point of the laser axis o + t·a nearest to the optical axis
    (the z axis); for an axis parallel to it, 0.2 m ahead."""
    # minimise |(o + t·a)_xy|²: t = −(o_xy·a_xy)/|a_xy|²
    axy = a[:2]
    if float(axy @ axy) < 1e-12:
        return 0.2
    t = -float(o[:2] @ axy) / float(axy @ axy)
    return float(o[2] + t * a[2])


def ring_geometry(K: np.ndarray, offset_m, axis, half_angles_rad, depth_m: float | None = None
                  ) -> RingGeometry:
    """The pixel scales of this camera and laser (module docstring). `depth_m`: the working
    depth if known (else from the laser axis, clamped to 0.05–3 m)."""
    K = np.asarray(K, dtype=np.float64)
    o = np.asarray(offset_m, dtype=np.float64)
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    th = np.asarray(half_angles_rad, dtype=np.float64)
    Z = float(np.clip(depth_m if depth_m is not None else _closest_depth(o, a), 0.05, 3.0))

    def pattern(z: float) -> tuple[np.ndarray, np.ndarray]:
        # cone ∩ plane z: points o + s·(cosα·a + sinα·(cosψ e1 + sinψ e2)), s from the plane
        e1 = np.cross(a, [0.0, 1.0, 0.0] if abs(a[1]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        psi = np.linspace(0.0, 2 * np.pi, 72, endpoint=False)
        ring_dirs = (np.cos(th)[:, None, None] * a
                     + np.sin(th)[:, None, None] * (np.cos(psi)[None, :, None] * e1
                                                    + np.sin(psi)[None, :, None] * e2))
        s = (z - o[2]) / ring_dirs[..., 2]
        P = o + s[..., None] * ring_dirs
        c = o + a * ((z - o[2]) / a[2])
        q = P @ K.T
        uv = q[..., :2] / q[..., 2:3]
        qc = K @ c
        return uv, qc[:2] / qc[2]

    uv, c = pattern(Z)
    radii = np.linalg.norm(uv - c, axis=-1).mean(axis=1)
    _, c2 = pattern(Z + 1e-3)
    par = float(np.linalg.norm(c2 - c))
    gaps = np.diff(np.concatenate([[0.0], radii]))
    return RingGeometry(Z, c, radii, float(gaps.min()), par, 1e-3 / max(par, 1e-9))
