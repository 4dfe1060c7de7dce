"""Packaging: the folders install under unique import names, and the wheel lists them all."""

from __future__ import annotations

import tomllib

from tests.paths import ROOT


def _packages_on_disk() -> set[str]:
    mapping = {"vfd_hal": "vfd_hal", "vfd_sim": "sim", "vfd_drivers": "drivers"}
    found = set()
    for name, folder in mapping.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            found.add(".".join((name, *rel.parts)) if rel.parts else name)
    return found


def test_every_package_folder_is_in_the_wheel_under_a_unique_name():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert cfg["package-dir"] == {"vfd_hal": "vfd_hal", "vfd_sim": "sim",
                                  "vfd_drivers": "drivers"}
    assert set(cfg["packages"]) == _packages_on_disk()
    assert not any(p.split(".")[0] in ("sim", "drivers") for p in cfg["packages"])


def test_the_installed_names_import_and_the_generic_ones_do_not(tmp_path):
    """Outside the repository (as an installed user runs it) `vfd_sim` and `vfd_drivers`
    import and nothing named `sim` or `drivers` was installed."""
    import subprocess
    import sys

    code = ("import importlib.util as u, sys; "
            "ok = [u.find_spec(m) is not None "
            "for m in ('vfd_sim.render', 'vfd_drivers.pa10.model')]; "
            "bad = [m for m in ('sim', 'drivers') if u.find_spec(m) is not None]; "
            "print(ok, bad); sys.exit(0 if all(ok) and not bad else 1)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, env={"PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stdout + out.stderr
