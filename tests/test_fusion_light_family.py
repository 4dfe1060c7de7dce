"""The randomised ring-image family (vfd_hal/bench/light_family.py) and the light path on
it: other cameras, standoffs and laser baselines, two independent renderers."""

import json

import numpy as np
import pytest

from vfd_hal.bench.light_family import cases, draw_case, line_error
from vfd_hal.cli.main import main
from vfd_hal.fusion.light import LightConfig, StructuredLightDetector


def detector_for(case) -> StructuredLightDetector:
    cfg = LightConfig.for_geometry(case.K, case.laser_offset_m, case.laser_axis,
                                   case.half_angles_deg)
    det = StructuredLightDetector(cfg)
    det.set_camera(case.K)
    return det


def test_family_is_seeded():
    a = draw_case(np.random.default_rng([5, 0, 1, 2]), "crease", "synth")
    b = next(c for i, c in enumerate(cases(3, 5, ("crease",), ("synth",))) if i == 2)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.truth, b.truth)
    assert a.params == b.params


@pytest.mark.parametrize("renderer", ["synth", "scene"])
@pytest.mark.parametrize("i", range(3))
def test_flat_points_lie_on_the_scene_plane(renderer, i):
    """Independent oracle: the renderer's base plane is z = 0 in the world; the surface
    stage's triangulated crossings, moved to the world with the case's camera pose, must lie
    on it (both renderers, any camera and laser of the family)."""
    from vfd_hal.bench import light_family as lf
    rng = np.random.default_rng([77, i])
    sc = lf._draw_scene(rng, "flat")
    img = lf.synthesize(sc, rng) if renderer == "synth" else lf.render_scene(sc, rng)
    case = lf.LightCase("flat", renderer, img, None, sc.K, tuple(sc.apex), tuple(sc.axis),
                        tuple(sc.half_deg))
    det = detector_for(case)
    smooth, binary = det._smooth_binary(img)
    X, g, cr = det.crease_finder.points(smooth, binary, sc.K)
    Xw = X @ sc.T_world_cam[:3, :3].T + sc.T_world_cam[:3, 3]
    assert len(X) >= 100
    z = Xw[:, 2]
    assert np.sqrt(np.mean(z ** 2)) <= 0.5e-3
    assert np.percentile(np.abs(z), 95) <= 1.0e-3
    assert det.detect(img).lines == []


def test_bench_light_json(capsys):
    assert main(["bench", "light", "--random", "1", "--seed", "3", "--renderer", "scene"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["by_kind"]) == {"step", "crease", "flat"}
    for s in doc["by_kind"].values():
        assert s["cases"] == 1 and 0.0 <= s["hit_rate"] <= 1.0
    assert doc["target_hit_rate"] == 0.95 and isinstance(doc["meets_target"], bool)
    assert doc["ranges"]["step_height_mm"] == [1.0, 10.0]


# The specification on a fixed-seed subset (seed 11, 4 images per kind and renderer):
# ≥ 95 % of the step and crease images within 2 px / 2°, no line on ≥ 95 % of the flats.
# Met on this subset for steps (8 of 8) and flats; on the whole family (docs/light.md,
# "Figures") steps reach 0.80–0.88 and creases 0.94–0.98, so the subset is no proof of it
# (its crease miss, seed 11 synth #3, is 2.8 px off).
@pytest.mark.parametrize("kind", [
    "step",
    pytest.param("crease", marks=pytest.mark.xfail(strict=True,
                                                   reason="creases: hit rate < 0.95")),
    "flat"])
def test_spec_on_a_fixed_subset(kind):
    hits = []
    for case in cases(4, 11, (kind,), ("synth", "scene")):
        lines = detector_for(case).detect(case.image).lines
        if case.truth is None:
            hits.append(not lines)
        else:
            hits.append(bool(lines) and max(line_error(lines[0].p1, lines[0].p2,
                                                       case.truth)) <= 2.0)
    assert np.mean(hits) >= 0.95


def test_split_line_recovers_a_line_through_ambiguous_labels():
    """`ring_kernels.split_line` against its definition: 600 points either side of a known
    line, 40 % of them fitting both planes (ring aliasing), 3 % fitting only the wrong one;
    the split's line is the true one and leaves at most the wrong ones on the wrong side."""
    from vfd_hal.fusion import ring_kernels as rk
    rng = np.random.default_rng(2026)
    uv = rng.uniform(0.0, 100.0, (600, 2))
    th = np.deg2rad(70.0)
    nrm = np.array([np.cos(th), np.sin(th)])
    on_b = (uv - 50.0) @ nrm > 0
    fa, fb = ~on_b, on_b.copy()
    both = rng.random(600) < 0.4
    fa[both] = fb[both] = True
    wrong = (rng.random(600) < 0.03) & ~both
    fa[wrong], fb[wrong] = on_b[wrong], ~on_b[wrong]
    cost, pt, n = rk.split_line(uv, fa, fb, 180, 12)
    assert 0 <= cost <= wrong.sum()
    assert abs(float(n @ nrm)) >= np.cos(np.deg2rad(3.0))
    assert abs(float((pt - 50.0) @ nrm)) <= 2.0            # the split passes near (50, 50)
    assert np.mean(((uv - pt) @ n > 0) == on_b) >= 0.97    # B's side is B's


def test_a_step_whose_rings_alias_is_found_by_the_split():
    """A 2.2 mm step seen from 0.27 m (seed 41, scene #5): many crossings fit both planes
    with some ring reading, so the nearest-plane labels are not separated by any line.
    Split by side (`_split_step`) the step line is within 2 px / 2°; without it, no line."""
    from dataclasses import replace
    case = list(cases(20, 41, ("step",), ("scene",)))[5]
    assert abs(case.params["step_mm"] + 2.164) < 1e-3
    det = detector_for(case)
    trace: list[str] = []
    ln = det.crease_line(case.image, trace)
    assert ln is not None and ln.kind == "step"
    assert max(line_error(ln.p1, ln.p2, case.truth)) <= 2.0
    assert any(t.startswith("split:") for t in trace)
    det.crease_finder.params = replace(det.crease_finder.params, split_max_wrong=0.0)
    assert det.crease_line(case.image) is None


def test_fused_direction_weights_by_inverse_variance():
    """`_fused_direction` against its definition: the angle halfway for equal variances, a
    quarter of the way for 3:1, the sign of the second direction, and `_direction_variance`
    against σ²/Σt² on points of known scatter."""
    from vfd_hal.fusion.triangulation import _direction_variance, _fused_direction
    d0, d1 = np.array([1.0, 0.0]), np.array([np.cos(0.1), np.sin(0.1)])
    assert np.allclose(_fused_direction(d0, 1.0, d1, 1.0), [np.cos(0.05), np.sin(0.05)])
    assert np.allclose(_fused_direction(-d0, 3.0, d1, 1.0), [np.cos(0.075), np.sin(0.075)])
    assert np.allclose(_fused_direction(d0, 1.0, d1, np.inf), d0)
    t = np.linspace(-10.0, 10.0, 21)
    r = np.where(np.arange(21) % 2 == 0, 0.5, -0.5)
    q = np.column_stack([t, r])
    want = float(np.sum(r * r) / 19) / float(np.sum(t * t))
    assert _direction_variance(q, np.zeros(2), np.array([1.0, 0.0])) == pytest.approx(want)


def test_a_step_edge_from_few_ring_ends_keeps_the_boundary_direction():
    """A 1.2 mm step (seed 42, synth #1): the first line (boundary midpoints) is 0.5 px /
    0.6° off; the four ring ends, on part of it only, give a line 2.2° off. Their
    directions weighted by their variances, the step line is within 2 px / 2°; the ends'
    direction alone is not."""
    import vfd_hal.fusion.triangulation as tri
    case = list(cases(20, 42, ("step",), ("synth",)))[1]
    assert abs(case.params["step_mm"] - 1.219) < 1e-3
    det = detector_for(case)
    trace: list[str] = []
    ln = det.crease_line(case.image, trace)
    assert ln is not None and ln.kind == "step" and "on the edge line" in trace[-1]
    assert max(line_error(ln.p1, ln.p2, case.truth)) <= 2.0
    fused = tri._fused_direction
    try:
        tri._fused_direction = lambda d0, v0, d1, v1: fused(d0, v0, d1, 0.0)  # ends only
        ln = det.crease_line(case.image)
    finally:
        tri._fused_direction = fused
    assert max(line_error(ln.p1, ln.p2, case.truth)) > 2.0


def test_perturbations_are_seeded_mono8_and_named():
    from vfd_hal.bench.light_family import PERTURBATIONS, perturb

    img = next(iter(cases(1, 3, ("step",), ("scene",)))).image
    for name in PERTURBATIONS:
        a = perturb(img, name, np.random.default_rng(1))
        b = perturb(img, name, np.random.default_rng(1))
        assert a.dtype == np.uint8 and a.shape == img.shape and np.array_equal(a, b), name
    assert np.array_equal(perturb(img, "none", np.random.default_rng(1)), img)
    # speckle multiplies: the dark background stays dark, the stripes spread
    sp = perturb(img, "speckle0.25", np.random.default_rng(1)).astype(float)
    lit = img >= 0.8 * img.max()
    assert 0.18 <= np.std(sp[lit] / img[lit]) <= 0.27
    with pytest.raises(ValueError, match="unknown perturbation 'blur9'"):
        perturb(img, "blur9", np.random.default_rng(1))


def test_bench_light_names_an_unknown_perturbation(capsys):
    assert main(["bench", "light", "--random", "1", "--perturb", "blur9"]) != 0
    err = capsys.readouterr().err
    assert "--perturb" in err and "speckle0.25" in err


def test_a_speckled_flat_gets_no_line_from_the_contour_pipeline():
    # per-pixel speckle of 25 % fragments the stripes: the surface stage reads the rings but
    # its flat test (98.5 % within 0.35 px) fails. The contour pipeline alone draws break lines
    # on some of these frames; where the stage read the rings, its verdict stands: no line.
    import cv2

    from vfd_hal.bench.light_family import perturb
    from vfd_hal.fusion.triangulation import UNREAD_RINGS

    no_line = contour_lines = 0
    for i, case in enumerate(cases(8, 11, ("flat",))):
        img = perturb(case.image, "speckle0.25", np.random.default_rng([11, i, 7]))
        det = detector_for(case)
        no_line += not det.detect(img).lines
        trace: list[str] = []
        det.crease_line(img, trace)
        assert trace and not trace[0].startswith(UNREAD_RINGS), trace
        _, binary = det._smooth_binary(img)
        raw = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        contour_lines += bool(det._contour_lines(binary, img.shape, raw).lines)
    assert no_line >= 15, no_line          # of 16 (one frame: a false crease)
    assert contour_lines >= 2, contour_lines


def test_the_contour_pipeline_runs_where_the_stage_cannot_read_the_rings(monkeypatch):
    import cv2

    # the stage's verdict stands where it read the rings; where it could not (too few
    # complete rays or points), the paper's contour pipeline gives the frame's lines
    case = next(iter(cases(1, 13, ("step",), ("scene",))))
    det = detector_for(case)
    _, binary = det._smooth_binary(case.image)
    raw = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    want = det._contour_lines(binary, case.image.shape, raw).lines
    assert want and want[0].kind == "break"

    def unread(smooth, binary, K, trace=None, contours=None):
        trace.append("no complete ray")

    monkeypatch.setattr(det.crease_finder, "find", unread)
    got = det.detect(case.image).lines
    assert [ln.kind for ln in got] == [ln.kind for ln in want]
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose([a.p1, a.p2], [b.p1, b.p2], atol=1e-9)


def test_bench_light_reports_progress_on_stderr_and_json_on_stdout(capfd):
    assert main(["bench", "light", "--random", "2", "--kind", "flat", "--renderer", "synth",
                 "--seed", "5"]) == 0
    out, err = capfd.readouterr()
    doc = json.loads(out)
    assert doc["by_kind"]["flat"]["cases"] == 2
    assert "1/2" in err and "2/2" in err and "flat synth #1" in err


def test_a_steps_ring_shift_and_ring_spacing_are_those_of_its_geometry():
    """`shift_px` (how far the step moves the rings at its line) against the small-step
    parallax by similar triangles: raised by h, the laser's spot at the line's point P moves
    (o − P)·h/o_z sideways (o: the apex, o_z its height) and, seen from the camera at height
    Z, a point raised by h moves (P − c)·h/Z away from the camera's foot c: the image moves
    f/Z times their sum (≈ f·b·h/Z², b the baseline, when o_z = Z). The ring spacing against
    f·tan(0.77°)·D/Z (D: the apex's distance to the pattern along the axis)."""
    from vfd_hal.bench import light_family as lf

    for i in range(8):
        sc = lf._draw_scene(np.random.default_rng([91, i]), "step")
        R, t = sc.T_world_cam[:3, :3], sc.T_world_cam[:3, 3]
        o = R @ sc.apex + t
        f, Z = sc.K[0, 0], t[2]
        move = (o[:2] - sc.point) / o[2] + (sc.point - t[:2]) / Z
        for h in (1e-4, 2e-4):                 # small: the linear parallax holds
            sc.height_m = h * np.sign(sc.height_m)
            assert sc.shift_px == pytest.approx(f / Z * h * np.hypot(*move), rel=0.05)
        a = R @ sc.axis
        D = -o[2] / a[2]                       # along the axis to the base plane
        assert sc.ring_spacing_px == pytest.approx(f * np.tan(np.radians(0.77)) * D / Z,
                                                   rel=0.1)
        sc.kind = "flat"
        assert sc.shift_px == 0.0


def test_bench_light_breaks_steps_down_by_their_ring_shift(capsys):
    assert main(["bench", "light", "--random", "3", "--seed", "5", "--kind", "step"]) == 0
    doc = json.loads(capsys.readouterr().out)
    steps = doc["by_kind"]["step"]
    for name in ("shift_px", "shift_over_ring_spacing"):
        bins = doc["steps_by"][name]
        assert sum(b["cases"] for b in bins) == steps["cases"] == 6
        assert sum(b["hits"] for b in bins) == steps["hits"]
        los = [b["range"][0] for b in bins]
        assert los == sorted(los)
        for b in bins:
            assert b["hit_rate"] == pytest.approx(b["hits"] / b["cases"], abs=1e-3)
    assert main(["bench", "light", "--random", "1", "--seed", "5", "--kind", "crease"]) == 0
    assert "steps_by" not in json.loads(capsys.readouterr().out)
