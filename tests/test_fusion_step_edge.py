"""The step line on the upper plane's ring ends (CreaseFinder._refine_step): the ends' line
replaces the first one only if it leaves no more labelled crossings on the wrong side —
the upper surface is lit up to its edge and hides or shadows the lower one beyond it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vfd_hal.bench.light_family import KINDS, draw_case, line_error
from vfd_hal.fusion import ring_kernels as rk
from vfd_hal.fusion.light import LightConfig, StructuredLightDetector


def _family_case(seed: int, renderer: str, i: int):
    # the case `vfd bench light --random N --seed S` draws as step #i of `renderer`
    rng = np.random.default_rng([seed, ("synth", "scene").index(renderer), KINDS.index("step"), i])
    return draw_case(rng, "step", renderer)


def _detector(case, **params) -> StructuredLightDetector:
    h, w = case.image.shape
    det = StructuredLightDetector(LightConfig.for_geometry(
        case.K, case.laser_offset_m, case.laser_axis, case.half_angles_deg, (w, h)))
    det.set_camera(case.K)
    if params:
        det.crease_finder.params = dataclasses.replace(det.crease_finder.params, **params)
    return det


@pytest.mark.parametrize(("seed", "renderer", "i"), [(2, "synth", 28), (200, "synth", 25)])
def test_ring_ends_on_the_lower_arcs_do_not_move_a_right_step_line(seed, renderer, i):
    """Two family steps (9.6 mm, 3.9 mm) whose best arc-end line runs through the lower
    plane's crossings, 12–24 px off the edge: the first line (within 2 px) stays."""
    case = _family_case(seed, renderer, i)
    trace: list[str] = []
    line = _detector(case).crease_line(case.image, trace)
    off, ang = line_error(line.p1, line.p2, case.truth)
    assert off <= 2.0 and ang <= 2.0, trace
    assert "more crossings on the wrong side" in trace[-1]
    unchecked = _detector(case, edge_max_wrong=10**9).crease_line(case.image)
    assert line_error(unchecked.p1, unchecked.p2, case.truth)[0] > 5.0   # what it was


def test_wrong_side_counts_only_points_that_fit_their_plane_alone():
    P = np.array([[0.0, 1], [0, 2], [0, -1], [0, -2], [0, 3], [0, -3], [0, 0.2]])
    labels = np.array([0, 0, 1, 1, 1, 0, 0])        # upper plane 0 above the line y = 0
    nrm = np.array([0.0, 1.0])
    both = np.zeros(7, np.bool_)
    w, nu, nl = rk.wrong_side(P, labels, both, 0, np.zeros(2), nrm, 0.5)
    assert (w, nu, nl) == (2, 4, 3)                 # (0, 3) lower above, (0, −3) upper below
    both[4] = True                                  # (0, 3) fits both planes: no evidence
    assert rk.wrong_side(P, labels, both, 0, np.zeros(2), nrm, 0.5)[:1] == (1,)
