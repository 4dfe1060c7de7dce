"""numba's njit as the project uses it: machine code cached on disk where it can be."""

from __future__ import annotations

from numba import njit


def jit(fn=None, **opts):
    """njit(nogil) with an on-disk cache where one can be kept (numba raises at decoration
    when no cache locator fits the file, e.g. a read-only zip): compiled per process then."""
    if fn is None:
        return lambda f: jit(f, **opts)
    try:
        return njit(cache=True, nogil=True, **opts)(fn)
    except RuntimeError:
        return njit(cache=False, nogil=True, **opts)(fn)


def warm_up_all() -> None:
    """Compile (or load from the cache) every kernel of the core: `make`'s install step runs
    it once so that no test or node process pays the JIT."""
    from vfd_hal import kinematics, surface
    from vfd_hal.fusion import ring_kernels, tracking

    for module in (ring_kernels, tracking, kinematics, surface):
        module.warm_up()
