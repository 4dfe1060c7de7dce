"""The light path's outputs on the guard set (tests/light_guard.py) are the ones stored in
tests/data/light_guard.json: an optimisation must not change what the detector returns.
Kinds, counts, ring labels and traces must be equal; coordinates agree to 1e-6 px (compiled
kernels may round the last bit differently from numpy)."""

import json

import numpy as np
import pytest

from tests.light_guard import PATH, _configs, guard_cases, image_digest, outputs

STORED = json.loads(PATH.read_text())
CASES = dict(guard_cases())


def _same(got, want, where: str) -> None:
    if isinstance(want, dict):
        assert isinstance(got, dict) and set(got) == set(want), f"{where}: keys {set(got)}"
        for k in want:
            _same(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), \
            f"{where}: {len(got)} items, stored {len(want)}"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            _same(g, w, f"{where}[{i}]")
    elif isinstance(want, float):
        assert got == pytest.approx(want, rel=1e-9, abs=1e-6), f"{where}: {got} != {want}"
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


def test_guard_set_is_complete():
    assert set(STORED) == set(CASES) and len(CASES) >= 15
    kinds = [o["lines"][0]["kind"] for s in STORED.values() for o in s["outputs"].values()
             if o["lines"]]
    assert {"step", "crease", "break"} <= set(kinds)       # every output path is guarded


@pytest.mark.parametrize("name", sorted(CASES))
def test_outputs_unchanged(name):
    case, want = CASES[name], STORED[name]
    assert image_digest(case.image) == want["image_sha256_16"], \
        "the guard image changed (renderer): regenerate with python -m tests.light_guard --write"
    for cfg_name, cfg in _configs(name, case).items():
        got = json.loads(json.dumps(outputs(cfg, case)))       # the same types as stored
        _same(got, want["outputs"][cfg_name], f"{name}/{cfg_name}")


def test_comparison_catches_a_moved_line():
    """The comparison itself: a line end moved by 1e-4 px is a difference."""
    name = next(n for n, s in STORED.items() if s["outputs"].get("cell", {}).get("lines"))
    moved = json.loads(json.dumps(STORED[name]["outputs"]["cell"]))
    moved["lines"][0]["ends"][0][0] += 1e-4
    with pytest.raises(AssertionError):
        _same(moved, STORED[name]["outputs"]["cell"], name)
    assert np.isfinite(moved["lines"][0]["ends"][0][0])


def test_no_frame_compiles_a_kernel():
    """Building a detector compiles (or loads) every kernel; frames of any kind, under any
    configuration of the guard set, then dispatch to machine code already there."""
    from numba.core.registry import CPUDispatcher

    from vfd_hal.fusion import ring_kernels as rk
    from vfd_hal.fusion.light import StructuredLightDetector

    StructuredLightDetector()
    kernels = {n: k for n in dir(rk) if isinstance(k := getattr(rk, n), CPUDispatcher)}
    before = {n: len(k.signatures) for n, k in kernels.items()}
    assert sum(v > 0 for v in before.values()) >= 12       # those called from Python
    for name, case in CASES.items():
        for cfg in _configs(name, case).values():
            outputs(cfg, case)
    assert {n: len(k.signatures) for n, k in kernels.items()} == before
