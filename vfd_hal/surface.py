"""Scene geometry: the base plane z = 0 (world frame, z up) with one discontinuity.

The discontinuity lies along a line on the base plane through (x0, y0) with unit direction
d = (cos a, sin a), a = direction_rad. Its in-plane normal n = (-sin a, cos a) points to the
*positive* side (left of d). Kinds:

- ``flat``:   z = 0 everywhere.
- ``step``:   z = height_m on the positive side, 0 elsewhere; the step face is the vertical
              plane through the line (between z = 0 and z = height_m).
- ``crease``: z = tan(angle_rad) * s on the positive side (s = signed distance to the line),
              0 elsewhere: the positive side is the base plane tilted by the angle about the line.

Everything is vectorised numpy and has no simulator dependency, so the mock backends, the
renderer and the PyBullet world share one definition.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from vfd_hal.jit import jit

Kind = Literal["flat", "step", "crease"]
_EPS = 1e-12
_KIND_CODE = {"flat": 0, "step": 1, "crease": 2}


@jit
def _highest(ox, oy, lift, tx, ty, px, py, n0, n1, kind, value):
    """`Surface.ball_rest`'s loop: per sample (tx + ox, ty + oy), the height as `height`
    computes it (the same operations in the same order) plus lift; the first maximum."""
    best, bi, bs = -np.inf, 0, 0.0
    for j in range(ox.shape[0]):
        s = (ox[j] + tx - px) * n0 + (oy[j] + ty - py) * n1
        h = 0.0
        if kind == 1 and s > 0.0:
            h = value
        elif kind == 2 and s > 0.0:
            h = value * s
        h = h + lift[j]
        if h > best:
            best, bi, bs = h, j, s
    return best, bi, bs


def warm_up() -> None:
    """Compile (or load from the cache) the footprint kernel on a tiny input."""
    z = np.zeros(2)
    _highest(z, z, z, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1, 0.0)


@dataclass(frozen=True)
class Surface:
    """A base plane with one straight discontinuity (see the module docstring)."""

    kind: Kind = "flat"
    point: tuple[float, float] = (0.0, 0.0)
    direction_rad: float = 0.0      # direction of the line in the base plane, from +x
    height_m: float = 0.0           # step height (kind="step"), may be negative
    angle_rad: float = 0.0         # tilt of the positive side (kind="crease"), |.| < 80°
    _d: np.ndarray = field(init=False, repr=False, compare=False)
    _n: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.kind not in ("flat", "step", "crease"):
            raise ValueError(f"Surface.kind must be flat|step|crease, got {self.kind!r}")
        if self.kind == "crease" and not abs(self.angle_rad) < np.deg2rad(80.0):
            raise ValueError(f"Surface.angle_rad must be within ±80°, got {self.angle_rad}")
        c, s = np.cos(self.direction_rad), np.sin(self.direction_rad)
        object.__setattr__(self, "_d", np.array([c, s]))
        object.__setattr__(self, "_n", np.array([-s, c]))

    @classmethod
    def from_direction(cls, kind: Kind, point: tuple[float, float],
                       direction: tuple[float, float], **kw: float) -> Surface:
        """Build from a (not necessarily unit) direction vector in the base plane."""
        return cls(kind=kind, point=point,
                   direction_rad=float(np.arctan2(direction[1], direction[0])), **kw)

    # --- line geometry -------------------------------------------------------------------
    @property
    def direction(self) -> np.ndarray:
        """Unit direction of the discontinuity line in the base plane (2-vector)."""
        return self._d.copy()

    @property
    def line_normal(self) -> np.ndarray:
        """Unit in-plane normal of the line, pointing to the raised/tilted side (2-vector)."""
        return self._n.copy()

    def signed_distance_to_line(self, x, y) -> np.ndarray:
        """Signed in-plane distance (m) of (x, y) to the line; > 0 on the positive side."""
        return (np.asarray(x) - self.point[0]) * self._n[0] + \
               (np.asarray(y) - self.point[1]) * self._n[1]

    def line_points(self, half_length_m: float = 1.0, z: float = 0.0) -> np.ndarray:
        """Two 3-D points on the discontinuity line (±half_length from `point`), at height z."""
        p0 = np.array([self.point[0], self.point[1], z])
        d = np.array([self._d[0], self._d[1], 0.0])
        return np.stack([p0 - half_length_m * d, p0 + half_length_m * d])

    # --- height field -------------------------------------------------------------------
    @property
    def _slope(self) -> float:
        return float(np.tan(self.angle_rad)) if self.kind == "crease" else 0.0

    def height(self, x, y) -> np.ndarray:
        """Surface height z (m) at (x, y); on the step line itself the lower side is used."""
        s = self.signed_distance_to_line(x, y)
        if self.kind == "step":
            return np.where(s > 0.0, self.height_m, 0.0)
        if self.kind == "crease":
            return np.where(s > 0.0, self._slope * s, 0.0)
        return np.zeros_like(s, dtype=np.float64)

    def normal(self, x, y) -> np.ndarray:
        """Upward unit surface normal(s) at (x, y), shape (..., 3). The step face is not
        returned here (it has no extent in x, y); `intersect` reports it."""
        s = np.asarray(self.signed_distance_to_line(x, y), dtype=np.float64)
        out = np.zeros(s.shape + (3,))
        out[..., 2] = 1.0
        if self.kind == "crease":
            out[s > 0.0] = self._tilted_normal()
        return out

    def _tilted_normal(self) -> np.ndarray:
        """Upward unit normal of the positive side (z up where it is not tilted)."""
        k = self._slope
        n0, n1 = self._n
        return np.array([-k * n0, -k * n1, 1.0]) / np.hypot(1.0, k)

    def ball_rest(self, ox: np.ndarray, oy: np.ndarray, lift: np.ndarray, tx: float,
                  ty: float) -> tuple[float, int, np.ndarray]:
        """Where a ball rests: over the samples (tx + ox, ty + oy) of its footprint, the
        largest height + lift (the lift of the ball at each sample), that sample's index and
        the upward normal there. The same numbers as `height`, `argmax` and `normal` on the
        sample arrays, in one compiled pass (the mock world asks at 1 kHz)."""
        n0, n1 = float(self._n[0]), float(self._n[1])
        best, i, s = _highest(ox, oy, lift, float(tx), float(ty), float(self.point[0]),
                              float(self.point[1]), n0, n1, _KIND_CODE[self.kind],
                              self.height_m if self.kind == "step" else self._slope)
        nrm = (self._tilted_normal() if self.kind == "crease" and s > 0.0
               else np.array([0.0, 0.0, 1.0]))
        return float(best), int(i), nrm

    def face_normal(self) -> np.ndarray:
        """Unit normal of the vertical step face, pointing to the low side."""
        sign = 1.0 if self.height_m >= 0.0 else -1.0
        return -sign * np.array([self._n[0], self._n[1], 0.0])

    # --- ray casting -------------------------------------------------------------------
    def intersect(self, origins: np.ndarray, dirs: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First intersection of rays o + t·d (t > 0) with the surface.

        origins: (3,) or (N, 3); dirs: (N, 3), need not be unit. Returns (points (N, 3),
        hit (N,) bool, normals (N, 3)); the t of a miss is +inf and its point is NaN.
        The step face is hit where a ray crosses the line's vertical plane between the two
        levels. Normals are the upward surface normals (face: towards the low side).
        """
        t, nrm = self.ray_t(origins, dirs)
        hit = np.isfinite(t)
        o = np.broadcast_to(np.asarray(origins, dtype=np.float64), np.shape(dirs))
        pts = o + np.where(hit, t, np.nan)[:, None] * dirs
        return pts, hit, nrm

    def ray_t(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray parameter t of the first hit (+inf on a miss) and the normal there (N, 3)."""
        o = np.asarray(origins, dtype=np.float64)
        d = np.asarray(dirs, dtype=np.float64)
        if o.ndim == 1:
            o = o[None, :]
        t, part = self.ray_t_soa(o[:, 0], o[:, 1], o[:, 2], d[:, 0], d[:, 1], d[:, 2])
        return t, self.part_normals()[part]

    def part_normals(self) -> np.ndarray:
        """Normals of the surface parts, indexed by the part label of `ray_t_soa`:
        0 base plane, 1 raised/tilted side, 2 step face."""
        return np.stack([np.array([0.0, 0.0, 1.0]), self._tilted_normal(), self.face_normal()])

    def ray_t_soa(self, ox, oy, oz, dx, dy, dz) -> tuple[np.ndarray, np.ndarray]:
        """`ray_t` on separate component arrays (scalars broadcast), in their dtype.

        Returns (t, part): t = +inf on a miss; part = 0 base plane, 1 raised/tilted side,
        2 step face (uint8). This is the renderer's hot path: no (N, 3) temporaries.
        """
        inf = np.inf
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = _positive(-oz / dz)
            if self.kind == "flat":
                return t0, np.zeros(np.shape(t0), dtype=np.uint8)
            # python floats, so that float32 inputs stay float32 (NEP 50)
            n0, n1 = float(self._n[0]), float(self._n[1])
            x0, y0 = float(self.point[0]), float(self.point[1])
            s_o = (ox - x0) * n0 + (oy - y0) * n1                          # signed distance
            s_d = dx * n0 + dy * n1                                        # its rate along t
            t0 = np.where(s_o + t0 * s_d <= 0.0, t0, inf)                  # base plane side
            if self.kind == "step":
                h = float(self.height_m)
                t1 = _positive((h - oz) / dz)
                t1 = np.where(s_o + t1 * s_d > 0.0, t1, inf)
                tf = _positive(-s_o / s_d)
                zf = oz + tf * dz
                tf = np.where((zf >= min(0.0, h)) & (zf <= max(0.0, h)), tf, inf)
            else:  # crease: z = k·s on the positive side
                k = self._slope
                t1 = _positive((k * s_o - oz) / (dz - k * s_d))
                t1 = np.where(s_o + t1 * s_d > 0.0, t1, inf)
                tf = None
        t = np.minimum(t0, t1)
        part = (t1 < t0).astype(np.uint8)
        if tf is not None:
            face = tf < t
            t = np.where(face, tf, t)
            part[face] = 2
        return t, part


def _positive(t: np.ndarray) -> np.ndarray:
    """Keep strictly positive finite ray parameters; everything else becomes +inf."""
    return np.where(t > _EPS, t, np.inf)   # NaN and -inf compare False
