"""`Surface.ball_rest` (the mock world's contact, one compiled pass) against the vectorised
height field it replaced there: the same numbers, bit for bit, on every kind of surface."""

import numpy as np
import pytest

from vfd_hal.surface import Surface
from vfd_sim.world import _FOOTPRINT_LIFT, _FOOTPRINT_X, _FOOTPRINT_Y

SURFACES = [Surface("flat"),
            Surface("step", point=(0.01, -0.02), direction_rad=1.2, height_m=0.004),
            Surface("step", point=(0.0, 0.0), direction_rad=-0.3, height_m=-0.007),
            Surface("crease", point=(-0.01, 0.0), direction_rad=1.57, angle_rad=0.35),
            Surface("crease", point=(0.0, 0.02), direction_rad=0.4, angle_rad=-0.6)]


@pytest.mark.parametrize("surface", SURFACES, ids=lambda s: f"{s.kind}-{s.direction_rad}")
def test_ball_rest_is_the_height_fields_maximum(surface):
    rng = np.random.default_rng(7)
    p = np.asarray(surface.point)
    # tips near the line (the footprint straddles it) and far from it
    tips = p + rng.normal(0.0, 0.004, (400, 2))
    for tx, ty in tips:
        xs, ys = _FOOTPRINT_X + tx, _FOOTPRINT_Y + ty
        hs = surface.height(xs, ys) + _FOOTPRINT_LIFT
        i = int(np.argmax(hs))
        want_n = np.asarray(surface.normal(np.array([xs[i]]), np.array([ys[i]]))).reshape(3)
        top, j, n = surface.ball_rest(_FOOTPRINT_X, _FOOTPRINT_Y, _FOOTPRINT_LIFT, tx, ty)
        assert top == float(hs[i]) and j == i
        assert np.array_equal(n, want_n)
