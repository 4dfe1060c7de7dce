"""`vfd backends`: every backend with a description, plugins' included."""

from __future__ import annotations

import json

from vfd_hal.cli.main import main
from vfd_hal.registry import BackendSpec
from vfd_hal.registry import summary_of as describe


def test_a_plugin_declares_its_description(capsys):
    assert main(["backends", "--json"]) == 0
    rows = {(r["kind"], r["backend"]): r
            for r in json.loads(capsys.readouterr().out)["backends"]}
    rft = rows[("ft", "robotous-rft")]
    assert rft["origin"].startswith("plugin") and rft["loads"]
    from vfd_robotous_rft.driver import RobotousRft

    assert rft["summary"] == RobotousRft.summary != ""
    assert all(r["summary"] for r in rows.values() if r["loads"])  # nobody left blank
    assert main(["backends"]) == 0
    assert f"robotous-rft   ok  {rft['origin']} {RobotousRft.summary}" in capsys.readouterr().out


def test_the_description_falls_back_to_the_docstring():
    class Documented:
        """First line.

        More."""

    class Declared(Documented):
        summary = "declared"

    spec = BackendSpec("ft", "x", "m:C")
    assert describe(spec, Documented) == "First line."
    assert describe(spec, Declared) == "declared"
    assert describe(BackendSpec("ft", "x", "m:C", summary="registry"), Declared) == "registry"
    assert describe(spec, None) == ""
