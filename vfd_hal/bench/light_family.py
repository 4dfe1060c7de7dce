"""A seeded, randomised family of ring-laser images with their truth lines, for
`vfd bench light` and the light-path tests.

Each case draws a camera (resolution 320×240 … 752×582, focal length, principal point,
a small tilt), a ring laser (baseline 0.05–0.15 m on either side of the camera, its axis
converging near the standoff, 7 rings k·0.77°), a standoff (0.15–0.30 m), a surface (flat, a
step of ±1–10 mm, a crease of ±10–45°, the line within ±30° of perpendicular to the path —
the path runs along the image u axis, as in the cell — anywhere in the ring pattern's view)
and image conditions (noise, ring thickness and intensity, blur, background shade, albedo
patches). `RANGES` documents the ranges; `draw_case(rng, kind)` draws one.

Two renderers, so that the detector is not fitted to one renderer's pixels:
- ``scene``: vfd_sim's `SceneRenderer` (hard-edged stripes, per-pixel ray casting), then the
  case's blur and noise;
- ``synth``: `synthesize` below, written independently: every pixel supersampled (3×3),
  a Gaussian beam profile across each ring, Lambertian falloff with the incidence angle,
  laser speckle (multiplicative, spatially correlated), an exact shadow test on the piecewise
  planar height field, an optical blur and shot + read noise.

Truth: for a crease the line on the surface (both sides meet there); for a step the
upper side's edge (the camera sees the upper surface up to it; the lower side's stripes end
at the face's shadow or under the edge), projected with the case's camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from vfd_hal.calibration import paper_half_angles
from vfd_hal.kinematics import rpy_matrix

KINDS = ("step", "crease", "flat")

RANGES: dict[str, object] = {
    "resolution": [(320, 240), (400, 300), (640, 480), (752, 582)],
    "focal_over_width": (1.1, 2.2),        # f = width × U(…): ring spacing 4.7–21 px
    "principal_point_offset": 0.06,        # ± fraction of the size
    "standoff_m": (0.15, 0.30),
    "baseline_m": (0.05, 0.15),            # either side of the camera, across the path
    "baseline_direction_deg": 15.0,        # ± off the camera's y axis
    "converge_over_standoff": (0.8, 1.25),  # where the laser axis crosses the optical axis
    "camera_tilt_deg": 2.0,
    "step_height_mm": (1.0, 10.0),         # either sign
    "crease_deg": (10.0, 45.0),            # either sign (concave and convex)
    "line_from_perpendicular_deg": 30.0,
    "line_offset_over_pattern": 0.8,       # line anywhere within ± this × outer ring radius
    "noise_sigma": (0.0, 5.0),
    "ring_thickness_deg": (0.15, 0.35),
    "ring_intensity": (120.0, 255.0),
    "background": (8.0, 55.0),
    "blur_sigma_px": (0.0, 1.0),
    "albedo_patches": (0, 3),              # darker/lighter patches ("friction patches")
}


@dataclass(slots=True)
class LightCase:
    """One image of the family, its geometry and its truth line (2×2 px; None: flat)."""

    kind: str
    renderer: str
    image: np.ndarray
    truth: np.ndarray | None
    K: np.ndarray
    laser_offset_m: tuple[float, float, float]
    laser_axis: tuple[float, float, float]
    half_angles_deg: tuple[float, ...]
    params: dict = field(default_factory=dict)


@dataclass(slots=True)
class _Scene:
    width: int
    height: int
    K: np.ndarray
    T_world_cam: np.ndarray
    apex: np.ndarray          # camera frame
    axis: np.ndarray          # camera frame, unit
    half_deg: np.ndarray
    kind: str
    point: np.ndarray         # a point of the line on the base plane (world x, y)
    direction: np.ndarray     # unit line direction (world x, y)
    height_m: float = 0.0
    crease_rad: float = 0.0
    noise: float = 0.0
    thickness_deg: float = 0.25
    intensity: float = 230.0
    background: float = 40.0
    blur: float = 0.0
    patches: list = field(default_factory=list)   # (x, y, radius_m, albedo)
    speckle: float = 0.0
    ring_spacing_px: float = 0.0  # mean radial spacing of the rings on the base plane, image

    @property
    def shift_px(self) -> float:
        """How far a step moves the rings in the image at its line: the laser ray through
        the line's point on the base plane, met at the raised side's height instead (0 but
        for steps)."""
        if self.kind != "step":
            return 0.0
        R, t = self.T_world_cam[:3, :3], self.T_world_cam[:3, 3]
        o = R @ self.apex + t
        P = np.array([self.point[0], self.point[1], 0.0])
        X = o + (P - o) * ((self.height_m - o[2]) / (P[2] - o[2]))
        q = (np.stack([P, X]) - t) @ R @ self.K.T
        uv = q[:, :2] / q[:, 2:3]
        return float(np.linalg.norm(uv[1] - uv[0]))

    @property
    def normal(self) -> np.ndarray:     # in-plane normal to the positive (raised) side
        return np.array([-self.direction[1], self.direction[0]])


def _u(rng, lo_hi) -> float:
    return float(rng.uniform(*lo_hi))


def _draw_scene(rng: np.random.Generator, kind: str) -> _Scene:
    R = RANGES
    while True:
        w, h = R["resolution"][int(rng.integers(len(R["resolution"])))]
        f = w * _u(rng, R["focal_over_width"])
        po = R["principal_point_offset"]
        K = np.array([[f, 0.0, (w - 1) / 2 + rng.uniform(-po, po) * w],
                      [0.0, f * rng.uniform(0.98, 1.02), (h - 1) / 2 + rng.uniform(-po, po) * h],
                      [0.0, 0.0, 1.0]])
        Z = _u(rng, R["standoff_m"])
        b = _u(rng, R["baseline_m"]) * (1.0 if rng.random() < 0.5 else -1.0)
        ang = np.deg2rad(rng.uniform(-1, 1) * R["baseline_direction_deg"])
        apex = np.array([b * np.sin(ang), b * np.cos(ang), rng.uniform(-0.02, 0.02)])
        conv = Z * _u(rng, R["converge_over_standoff"])
        axis = np.array([0.0, 0.0, conv]) - apex
        axis /= np.linalg.norm(axis)
        tilt = np.deg2rad(rng.uniform(-1, 1, 2) * R["camera_tilt_deg"])
        # camera looking down at (0, 0, Z): image x = world +x, image y = world −y
        R0 = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
        Rc = R0 @ rpy_matrix(tilt[0], tilt[1], 0.0)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rc, [0.0, 0.0, Z]
        half = np.asarray(paper_half_angles())
        # the ring pattern on the base plane: its centre and outer radius, and in the image
        o_w = Rc @ apex + T[:3, 3]
        a_w = Rc @ axis
        if a_w[2] >= -0.3:
            continue
        c_w = o_w + a_w * (-o_w[2] / a_w[2])
        r_out = np.linalg.norm(c_w - o_w) * np.tan(np.deg2rad(half[-1]))
        ring = c_w + r_out * np.stack([np.cos(np.linspace(0, 2 * np.pi, 24)),
                                       np.sin(np.linspace(0, 2 * np.pi, 24)),
                                       np.zeros(24)], axis=1)
        pc = (ring - T[:3, 3]) @ Rc
        uv = (pc @ K.T)[:, :2] / (pc @ K.T)[:, 2:3]
        margin = 6.0
        if uv[:, 0].min() < margin or uv[:, 1].min() < margin or \
                uv[:, 0].max() > w - 1 - margin or uv[:, 1].max() > h - 1 - margin:
            continue                   # the cell is arranged so that the rings are in view
        break
    # the line: within ±30° of perpendicular to the path (world x), anywhere in the pattern
    phi = np.pi / 2 + np.deg2rad(rng.uniform(-1, 1) * R["line_from_perpendicular_deg"])
    d = np.array([np.cos(phi), np.sin(phi)])
    if rng.random() < 0.5:
        d = -d                         # which side is raised / tilted
    n = np.array([-d[1], d[0]])
    p = c_w[:2] + n * rng.uniform(-1, 1) * R["line_offset_over_pattern"] * r_out
    sc = _Scene(w, h, K, T, apex, axis, half, kind, p, d)
    centre = (((c_w - T[:3, 3]) @ Rc) @ K.T)
    sc.ring_spacing_px = float(np.linalg.norm(uv - centre[:2] / centre[2], axis=1).mean()
                               / len(half))
    if kind == "step":
        sc.height_m = _u(rng, R["step_height_mm"]) * 1e-3 * (1 if rng.random() < 0.5 else -1)
    elif kind == "crease":
        sc.crease_rad = np.deg2rad(_u(rng, R["crease_deg"])) * (1 if rng.random() < 0.5 else -1)
    sc.noise = _u(rng, R["noise_sigma"])
    sc.thickness_deg = _u(rng, R["ring_thickness_deg"])
    sc.intensity = _u(rng, R["ring_intensity"])
    sc.background = _u(rng, R["background"])
    sc.blur = _u(rng, R["blur_sigma_px"])
    sc.speckle = rng.uniform(0.0, 0.35)
    for _ in range(int(rng.integers(R["albedo_patches"][0], R["albedo_patches"][1] + 1))):
        sc.patches.append((c_w[0] + rng.uniform(-1.5, 1.5) * r_out,
                           c_w[1] + rng.uniform(-1.5, 1.5) * r_out,
                           rng.uniform(0.2, 0.8) * r_out, rng.uniform(0.55, 1.0)))
    return sc


# --- surface geometry (written out here, independent of vfd_hal.surface) -------------------
def _heights(sc: _Scene, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    s = (x - sc.point[0]) * sc.normal[0] + (y - sc.point[1]) * sc.normal[1]
    if sc.kind == "step":
        return np.where(s > 0, sc.height_m, 0.0)
    if sc.kind == "crease":
        return np.where(s > 0, np.tan(sc.crease_rad) * s, 0.0)
    return np.zeros_like(x)


def _cast(sc: _Scene, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hit t ≥ 0 of rays o + t·d (d (N, 3), world) and a part label (0 base, 1 other
    side, 2 step face); t = inf on a miss."""
    nx, ny = sc.normal
    s_o = (o[0] - sc.point[0]) * nx + (o[1] - sc.point[1]) * ny
    s_d = d[:, 0] * nx + d[:, 1] * ny
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = -o[2] / d[:, 2]
        t0 = np.where((t0 > 0) & (s_o + t0 * s_d <= 0), t0, np.inf)
        if sc.kind == "flat":
            return np.where(t0 > 0, -o[2] / d[:, 2], np.inf), np.zeros(len(d), np.uint8)
        if sc.kind == "step":
            h = sc.height_m
            t1 = (h - o[2]) / d[:, 2]
            t1 = np.where((t1 > 0) & (s_o + t1 * s_d > 0), t1, np.inf)
            tf = -s_o / s_d
            zf = o[2] + tf * d[:, 2]
            tf = np.where((tf > 0) & (zf >= min(0, h)) & (zf <= max(0, h)), tf, np.inf)
        else:
            k = np.tan(sc.crease_rad)
            t1 = (k * s_o - o[2]) / (d[:, 2] - k * s_d)
            t1 = np.where((t1 > 0) & (s_o + t1 * s_d > 0), t1, np.inf)
            tf = np.full(len(d), np.inf)
    t = np.minimum(np.minimum(t0, t1), tf)
    part = np.where(tf <= t, 2, np.where(t1 <= t0, 1, 0)).astype(np.uint8)
    return t, part


def _part_normals(sc: _Scene) -> np.ndarray:
    nx, ny = sc.normal
    k = np.tan(sc.crease_rad)
    tilt = np.array([-k * nx, -k * ny, 1.0]) / np.hypot(1.0, k)
    face = -np.sign(sc.height_m or 1.0) * np.array([nx, ny, 0.0])
    return np.stack([[0.0, 0.0, 1.0], tilt, face])


def _laser_light(sc: _Scene, P: np.ndarray, part: np.ndarray, dw: np.ndarray,
                 hit: np.ndarray, alb: np.ndarray) -> np.ndarray:
    """Laser irradiance seen at surface points P (N, 3): a Gaussian profile (FWHM = the
    ring thickness) around each ring's cone angle, Lambertian in the incidence angle, zero
    in the shadow of the height field."""
    Rc, tc = sc.T_world_cam[:3, :3], sc.T_world_cam[:3, 3]
    L = Rc @ sc.apex + tc
    a = Rc @ sc.axis
    V = P - L
    dist = np.linalg.norm(V, axis=1)
    ang = np.degrees(np.arccos(np.clip(V @ a / np.maximum(dist, 1e-12), -1, 1)))
    sig = sc.thickness_deg / 2.355
    out = np.zeros(len(P))
    idx = np.flatnonzero(hit & (ang < sc.half_deg[-1] + 4 * sig))
    prof = np.exp(-0.5 * ((ang[idx, None] - sc.half_deg[None, :]) / sig) ** 2).sum(axis=1)
    keep = prof > 1e-3
    idx, prof = idx[keep], prof[keep]
    Vi = V[idx]
    blocked = np.zeros(len(idx), dtype=bool)
    if sc.kind != "flat":
        # the height field is piecewise planar with one break at the line (s = 0), so the
        # segment L→P is blocked iff it passes the line's vertical plane below the higher
        # of the two surfaces there (step: max(0, h); crease: 0)
        nx, ny = sc.normal
        s_l = (L[0] - sc.point[0]) * nx + (L[1] - sc.point[1]) * ny
        s_v = Vi[:, 0] * nx + Vi[:, 1] * ny
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = -s_l / s_v
        z_at = L[2] + tt * Vi[:, 2]
        top = max(0.0, sc.height_m) if sc.kind == "step" else 0.0
        blocked = (tt > 0) & (tt < 1 - 1e-6) & (z_at < top - 1e-6)
    nrm = _part_normals(sc)[part[idx]]
    incid = np.abs(np.einsum("ij,ij->i", nrm, -Vi)) / dist[idx]
    out[idx] = (~blocked) * sc.intensity * alb[idx] * prof * (0.35 + 0.65 * incid)
    return out


def _surface_at(sc: _Scene, uv: np.ndarray):
    """Hit points, part labels, world ray directions, hit mask and albedo of pixels uv."""
    Rc, tc = sc.T_world_cam[:3, :3], sc.T_world_cam[:3, 3]
    dc = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(sc.K).T
    dw = dc @ Rc.T
    t, part = _cast(sc, tc, dw)
    hit = np.isfinite(t)
    P = tc + np.where(hit, t, 0.0)[:, None] * dw
    alb = np.ones(len(P))
    for (px, py, pr, pa) in sc.patches:
        alb[(P[:, 0] - px) ** 2 + (P[:, 1] - py) ** 2 <= pr * pr] = pa
    return P, part, dw, hit, alb


def synthesize(sc: _Scene, rng: np.random.Generator, supersample: int = 3) -> np.ndarray:
    """The independent renderer (module docstring): a float model of the sensor, mono8.
    Pixels near a ring are supersampled s×s (the rest is smooth shading)."""
    w, h, s = sc.width, sc.height, supersample
    v, u = np.mgrid[0:h, 0:w]
    uv = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
    P, part, dw, hit, alb = _surface_at(sc, uv)
    nrm = _part_normals(sc)[part]
    view = np.abs(np.einsum("ij,ij->i", nrm, dw)) / np.linalg.norm(dw, axis=1)
    img = sc.background * alb * (0.6 + 0.4 * view)
    # which pixels can see a ring: the angle to the axis within the profile's reach plus a
    # pixel's angular footprint (the angle's gradient), or a step face nearby
    Rc, tc = sc.T_world_cam[:3, :3], sc.T_world_cam[:3, 3]
    V = P - (Rc @ sc.apex + tc)
    ang = np.degrees(np.arccos(np.clip(V @ (Rc @ sc.axis) / np.linalg.norm(V, axis=1), -1, 1)))
    ang = np.where(hit, ang, 90.0).reshape(h, w)
    gy, gx = np.gradient(ang)
    foot = np.minimum(np.hypot(gx, gy), 1.0)
    near = np.min(np.abs(ang[..., None] - sc.half_deg), axis=-1) < \
        2.5 * sc.thickness_deg + 1.5 * foot
    near = cv2.dilate(near.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    pix = np.flatnonzero(near.ravel())
    off = (np.arange(s) + 0.5) / s - 0.5
    ou, ov = np.meshgrid(off, off)
    sub = (uv[pix][:, None, :] + np.stack([ou.ravel(), ov.ravel()], axis=1)[None]).reshape(-1, 2)
    Ps, parts, dws, hits, albs = _surface_at(sc, sub)
    light = _laser_light(sc, Ps, parts, dws, hits, albs).reshape(len(pix), s * s).mean(axis=1)
    img[pix] += light
    img = img.reshape(h, w)
    if sc.speckle > 0:       # speckle: multiplicative, correlated over ~1 px, on the laser part
        sp = cv2.GaussianBlur(rng.gamma(4.0, 0.25, (h, w)), (0, 0), 0.8)
        sp = np.clip(1.0 + 2.0 * sc.speckle * (sp / sp.mean() - 1.0), 0.2, 2.0)
        lit = np.zeros(h * w)
        lit[pix] = light
        img = img + lit.reshape(h, w) * (sp - 1.0)
    if sc.blur > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), sc.blur)
    img = img + rng.normal(0.0, 1.0, img.shape) * np.sqrt(sc.noise ** 2 + 0.05 * img)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_scene(sc: _Scene, rng: np.random.Generator) -> np.ndarray:
    """The same case through vfd_sim's SceneRenderer (hard-edged stripes), then blur and
    noise. Albedo patches are not modelled by that renderer (it has grey marks instead)."""
    from vfd_hal.surface import Surface
    from vfd_hal.types import CameraIntrinsics
    from vfd_sim.render import RingLaser, SceneRenderer

    K = sc.K
    intr = CameraIntrinsics(sc.width, sc.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    kind = sc.kind
    surf = Surface(kind=kind, point=tuple(sc.point),
                   direction_rad=float(np.arctan2(sc.direction[1], sc.direction[0])),
                   height_m=sc.height_m, angle_rad=sc.crease_rad)
    laser = RingLaser(offset_m=tuple(sc.apex), axis=tuple(sc.axis),
                      half_angles_deg=tuple(sc.half_deg), thickness_deg=sc.thickness_deg,
                      intensity=int(round(sc.intensity)))
    r = SceneRenderer(intr, surf, laser=laser, background=int(round(sc.background)))
    img = r.render(sc.T_world_cam, laser_on=True).astype(np.float64)
    if sc.blur > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), sc.blur)
    img += rng.normal(0.0, sc.noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def truth_line(sc: _Scene) -> np.ndarray | None:
    """Two pixels on the truth line (module docstring), None for flat."""
    if sc.kind == "flat":
        return None
    z = max(sc.height_m, 0.0) if sc.kind == "step" else 0.0
    P = np.array([[*(sc.point - 0.05 * sc.direction), z], [*(sc.point + 0.05 * sc.direction), z]])
    pc = (P - sc.T_world_cam[:3, 3]) @ sc.T_world_cam[:3, :3]
    q = pc @ sc.K.T
    return q[:, :2] / q[:, 2:3]


def draw_case(rng: np.random.Generator, kind: str, renderer: str = "synth") -> LightCase:
    """One case of `kind` (step, crease, flat) drawn from `RANGES`, rendered by `renderer`
    (synth or scene)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    sc = _draw_scene(rng, kind)
    if renderer == "synth":
        img = synthesize(sc, rng)
    elif renderer == "scene":
        img = render_scene(sc, rng)
    else:
        raise ValueError(f"renderer must be synth or scene, got {renderer!r}")
    params = {"width": sc.width, "height": sc.height, "f_px": float(sc.K[0, 0]),
              "standoff_m": float(sc.T_world_cam[2, 3]),
              "baseline_m": float(np.linalg.norm(sc.apex)),
              "step_mm": sc.height_m * 1e3, "crease_deg": float(np.degrees(sc.crease_rad)),
              "noise": sc.noise, "blur": sc.blur, "intensity": sc.intensity,
              "background": sc.background, "thickness_deg": sc.thickness_deg,
              "ring_spacing_px": sc.ring_spacing_px, "shift_px": sc.shift_px}
    return LightCase(kind, renderer, img, truth_line(sc), sc.K, tuple(map(float, sc.apex)),
                     tuple(map(float, sc.axis)), tuple(map(float, sc.half_deg)), params)


def cell_case(kind: str, seed: int, edge_deg: float = 90.0, offset_m: float = 0.0,
              height_m: float = 0.005, crease_deg: float = 30.0, noise: float = 2.0,
              K: np.ndarray | None = None, size: tuple[int, int] = (320, 240),
              apex=(0.0, 0.1, 0.0), axis=(0.0, -0.4472136, 0.89442719),
              standoff_m: float = 0.2, renderer: str = "synth") -> LightCase:
    """One image of a fixed geometry (default: the mock cell's, f = 400 px at 320×240, the
    laser 0.10 m along image +y, standoff 0.20 m), a line through the ring centre's foot
    point moved `offset_m` along its normal, at `edge_deg` in the world (x, y) plane;
    rendered by `renderer` (seeded). Other conditions: a clean 200-grey ring, background 40."""
    w, h = size
    if K is None:
        f = 400.0 * w / 320.0
        K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    apex = np.asarray(apex, dtype=np.float64)
    ax = np.asarray(axis, dtype=np.float64)
    ax = ax / np.linalg.norm(ax)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    T[:3, 3] = [0.0, 0.0, standoff_m]
    o_w, a_w = T[:3, :3] @ apex + T[:3, 3], T[:3, :3] @ ax
    c_w = o_w + a_w * (-o_w[2] / a_w[2])
    e = np.deg2rad(edge_deg)
    d = np.array([np.cos(e), np.sin(e)])
    sc = _Scene(w, h, np.asarray(K, dtype=np.float64), T, apex, ax,
                np.asarray(paper_half_angles()), kind, c_w[:2] + offset_m * np.array([-d[1], d[0]]),
                d, noise=noise, intensity=200.0, background=40.0)
    if kind == "step":
        sc.height_m = height_m
    elif kind == "crease":
        sc.crease_rad = np.deg2rad(crease_deg)
    rng = np.random.default_rng(seed)
    img = synthesize(sc, rng) if renderer == "synth" else render_scene(sc, rng)
    return LightCase(kind, renderer, img, truth_line(sc), sc.K, tuple(map(float, apex)),
                     tuple(map(float, ax)), tuple(map(float, sc.half_deg)),
                     {"edge_deg": edge_deg, "offset_mm": offset_m * 1e3,
                      "step_mm": sc.height_m * 1e3, "crease_deg": crease_deg
                      if kind == "crease" else 0.0})


def cases(n: int, seed: int, kinds=KINDS, renderers=("synth", "scene")):
    """n cases per kind and renderer, from one seed (case i of a kind and renderer is the same
    whatever n and the other kinds and renderers asked for)."""
    for renderer in renderers:
        for kind in kinds:
            for i in range(n):
                rng = np.random.default_rng([seed, ("synth", "scene").index(renderer),
                                             KINDS.index(kind), i])
                yield draw_case(rng, kind, renderer)


def _gamma(img: np.ndarray, g: float) -> np.ndarray:
    return np.clip(255.0 * (img / 255.0) ** g, 0, 255)


def _jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)


def _dim(img: np.ndarray, f: float) -> np.ndarray:
    bg = float(np.median(img))
    return bg + (img.astype(np.float64) - bg) * f


def _vignette(img: np.ndarray, k: float) -> np.ndarray:
    h, w = img.shape
    y, x = np.mgrid[0:h, 0:w]
    r = np.hypot((x - w / 2) / (w / 2), (y - h / 2) / (h / 2))
    return img * (1.0 - k * r * r)


# What another camera, lens or renderer does to the same image, for `vfd bench light
# --perturb`: each takes a mono8 image and a seeded generator and returns a mono8 image.
# "speckle" is per-pixel (uncorrelated) multiplicative noise, as a laser on a diffuse
# surface gives with a lens that resolves the speckle grains; the synth renderer's own
# speckle is correlated over ~1 px and only on the stripes.
PERTURBATIONS: dict[str, object] = {
    "none": lambda im, rng: im,
    "gamma0.6": lambda im, rng: _gamma(im, 0.6),
    "gamma1.8": lambda im, rng: _gamma(im, 1.8),
    "jpeg60": lambda im, rng: _jpeg(im, 60),
    "dim0.5": lambda im, rng: _dim(im, 0.5),
    "vignette0.35": lambda im, rng: _vignette(im, 0.35),
    "speckle0.15": lambda im, rng: im * (1.0 + 0.15 * rng.standard_normal(im.shape)),
    "speckle0.25": lambda im, rng: im * (1.0 + 0.25 * rng.standard_normal(im.shape)),
}


def check_perturbation(name: str) -> None:
    """ValueError naming the known perturbations unless `name` is one."""
    if name not in PERTURBATIONS:
        raise ValueError(f"unknown perturbation {name!r}; known: {', '.join(PERTURBATIONS)}")


def perturb(img: np.ndarray, name: str, rng: np.random.Generator) -> np.ndarray:
    """`img` as `PERTURBATIONS[name]` changes it (mono8 in, mono8 out)."""
    check_perturbation(name)
    out = PERTURBATIONS[name](img, rng)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def line_error(p1, p2, truth: np.ndarray) -> tuple[float, float]:
    """(max distance px of the segment's end points to the truth line, angle difference °)."""
    d = truth[1] - truth[0]
    d = d / np.linalg.norm(d)
    off = max(abs(d[0] * (p - truth[0])[1] - d[1] * (p - truth[0])[0])
              for p in (np.asarray(p1), np.asarray(p2)))
    e = np.asarray(p2) - np.asarray(p1)
    a = np.degrees(np.arctan2(e[1], e[0]) - np.arctan2(d[1], d[0]))
    return float(off), float(abs((a + 90.0) % 180.0 - 90.0))
