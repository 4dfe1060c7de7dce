"""Device lifecycle, the backend registry, plugins by entry point, open_device."""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest

from tests.paths import CONFIGS, SCENARIO
from vfd_hal import DeviceContext, open_device, registry
from vfd_hal.device import State
from vfd_hal.errors import BackendError, DeviceFault, LifecycleError
from vfd_hal.scenario import load_scenario
from vfd_hal.types import LaserCommand, Twist


@pytest.fixture
def ctx():
    t = [0.0]
    c = DeviceContext(clock=lambda: t[0], scenario=load_scenario(SCENARIO), seed=5)
    c.t = t  # let the test move the clock
    return c


def test_context_manager_configures_activates_and_closes(ctx):
    arm = open_device("arm", "mock", context=ctx)
    assert arm.state is State.UNCONFIGURED
    with arm as a:
        assert a.state is State.ACTIVE
        a.write(Twist([0.0, 0.0, 0.01], [0.0, 0.0, 0.0]))
    assert arm.state is State.FINALIZED


def test_commands_only_while_active_and_reads_while_inactive(ctx):
    laser = open_device("laser", "mock", context=ctx)
    laser.configure()
    assert laser.read().on is False  # reads work once configured
    with pytest.raises(LifecycleError, match="write\\(\\) needs an active device"):
        laser.write(LaserCommand(True))
    laser.activate()
    laser.write(LaserCommand(True))
    assert laser.read().on
    laser.deactivate()  # deactivation is the safe state: laser off
    assert laser.read().on is False
    laser.close()
    with pytest.raises(LifecycleError):
        laser.read()


def test_fault_stops_safely_and_needs_recover(ctx):
    arm = open_device("arm", "mock", context=ctx)
    arm.configure()
    arm.activate()
    arm.write(Twist([0.0, 0.0, 0.02], [0.0, 0.0, 0.0]))
    ctx.t[0] = 0.1
    z0 = arm.read().tool_pose.position[2]
    arm.fault("test: encoder glitch")
    assert arm.state is State.FAULT and "encoder glitch" in arm.fault_reason
    ctx.t[0] = 0.5
    with pytest.raises(LifecycleError, match="encoder glitch"):
        arm.read()
    arm.recover()
    assert arm.read().tool_pose.position[2] == pytest.approx(z0, abs=1e-9)  # it held still
    with pytest.raises(LifecycleError):
        arm.write(Twist.zero())  # recovered to INACTIVE, not ACTIVE
    arm.activate()
    ctx.t[0] = 0.6
    assert arm.read().tool_pose.position[2] == pytest.approx(z0, abs=1e-9)  # no jump
    arm.close()


def test_device_fault_raised_by_a_backend_faults_the_device(ctx):
    ft = open_device("ft", "mock", context=ctx)
    ft.configure()

    def broken():
        raise DeviceFault("checksum mismatch")

    ft._read = broken
    with pytest.raises(DeviceFault):
        ft.read()
    assert ft.state is State.FAULT and ft.fault_reason == "ft:mock: checksum mismatch"


def test_unknown_backend_and_kind_and_bad_params(ctx):
    with pytest.raises(BackendError, match="unknown ft backend 'nope'; available: mock"):
        open_device("ft", "nope")
    with pytest.raises(BackendError, match="unknown device kind 'gripper'"):
        open_device("gripper", "mock")
    with pytest.raises(BackendError, match="width"):
        open_device("camera", "mock", context=ctx, width="wide")
    with pytest.raises(BackendError, match="camera backend 'mock': colour: unknown parameter"):
        open_device("camera", "mock", context=ctx, colour="red")


def test_mock_backends_need_a_scenario():
    ft = open_device("ft", "mock")
    with pytest.raises(BackendError, match="need a scenario"):
        ft.configure()


def test_missing_vendor_package_fails_only_when_chosen(monkeypatch):
    spec = registry.BackendSpec("ft", "vendorx", "vendorx_driver:Sensor", ("vendorx_sdk",))
    monkeypatch.setattr(registry, "_BUILTIN", registry._BUILTIN + (spec,))
    assert any(s.name == "vendorx" for s in registry.backends("ft"))
    with pytest.raises(BackendError, match="needs the Python package\\(s\\) vendorx_sdk"):
        registry.load("ft", "vendorx")


def test_an_installed_package_with_an_entry_point_adds_a_backend(tmp_path, monkeypatch, ctx):
    pkg = tmp_path / "acme_ft"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(textwrap.dedent("""
        import numpy as np
        from vfd_hal.device import ForceTorqueSensor, Params
        from vfd_hal.types import Wrench

        class AcmeParams(Params):
            offset_n: float = 1.5

        class AcmeFt(ForceTorqueSensor):
            Params = AcmeParams

            def _read(self):
                return Wrench(np.full(3, self.params.offset_n), np.zeros(3))
    """))
    dist = tmp_path / "acme_ft-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: acme-ft\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[vfd_hal.backends]\nft.acme = acme_ft:AcmeFt\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.refresh()
    try:
        spec = registry.spec("ft", "acme")
        assert spec.origin == "plugin (acme-ft)"
        with open_device("ft", "acme", context=ctx, offset_n=2.5) as ft:
            assert np.allclose(ft.read().force, 2.5)
    finally:
        sys.modules.pop("acme_ft", None)
        monkeypatch.undo()
        registry.refresh()


def test_importing_vfd_hal_imports_no_hardware_library_no_pybullet_no_sim_no_drivers():
    """The core (with its config loading, runner and CLI) imports neither a hardware library
    nor the simulation or the drivers: those load only when a backend is chosen."""
    import subprocess

    code = ("import sys, vfd_hal, vfd_hal.config, vfd_hal.runtime.runner, vfd_hal.cli.main, "
            "vfd_hal.calibration, vfd_hal.scenario; "
            f"vfd_hal.config.load_config({str(CONFIGS / 'mock.yaml')!r}, load_backends=False); "
            "bad = [m for m in ('pybullet', 'can', 'harvesters', 'genicam', 'serial', 'gpiod', "
            "'vfd_sim', 'vfd_drivers') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def _install_entry_points(tmp_path, monkeypatch, lines: list[str]) -> None:
    """A fake installed distribution `acme-ft` whose entry points are `lines`."""
    pkg = tmp_path / "acme_ft"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text(textwrap.dedent('''
        from vfd_hal.device import ForceTorqueSensor

        class AcmeFt(ForceTorqueSensor):
            """Acme six-axis sensor, the documented way."""

            def _read(self):
                raise NotImplementedError
    '''))
    dist = tmp_path / "acme_ft-1.0.dist-info"
    dist.mkdir(exist_ok=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: acme-ft\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[vfd_hal.backends]\n" + "\n".join(lines) + "\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.refresh()


def test_a_plugin_may_not_shadow_a_built_in_and_malformed_names_are_reported(
        tmp_path, monkeypatch, capsys):
    from vfd_hal.cli.main import main

    _install_entry_points(tmp_path, monkeypatch, [
        "ft.mock = acme_ft:AcmeFt", "gripper.x = acme_ft:AcmeFt", "ftnodot = acme_ft:AcmeFt",
        "ft.acme = acme_ft:AcmeFt", "ft.nocolon = acme_ft.AcmeFt"])
    try:
        assert registry.load("ft", "mock").__module__ == "vfd_sim.mock_backends"
        assert registry.spec("ft", "acme").origin == "plugin (acme-ft)"
        reasons = dict(registry.rejected_plugins())
        assert reasons == {
            "ft.mock = acme_ft:AcmeFt (acme-ft)": "shadows the built-in backend ft.mock",
            "gripper.x = acme_ft:AcmeFt (acme-ft)":
                "unknown kind 'gripper' (kinds: arm, camera, ft, laser)",
            "ftnodot = acme_ft:AcmeFt (acme-ft)":
                "name must be <kind>.<backend>, e.g. ft.my-sensor",
            "ft.nocolon = acme_ft.AcmeFt (acme-ft)": "value must be package.module:Class",
        }
        assert main(["backends"]) == 0
        out = capsys.readouterr().out
        ft_rows = out.split("ft:\n")[1].split("laser:")[0]
        assert [r.split()[0] for r in ft_rows.splitlines() if r.strip()].count("mock") == 1
        assert "acme           ok  plugin (acme-ft)" in out
        assert "Acme six-axis sensor, the documented way" in out  # docstring as summary
        assert "ft.mock = acme_ft:AcmeFt (acme-ft): shadows the built-in backend ft.mock" in out
        assert "gripper.x = acme_ft:AcmeFt (acme-ft): unknown kind 'gripper'" in out
    finally:
        sys.modules.pop("acme_ft", None)
        monkeypatch.undo()
        registry.refresh()


def test_backends_params_prints_every_param(capsys):
    from vfd_hal.cli.main import main

    assert main(["backends", "--params", "camera", "mock"]) == 0
    out = capsys.readouterr().out
    assert "  width (int; default 320; >= 16, <= 4096)" in out
    assert main(["backends", "--params", "camera", "nope"]) == 2
    assert "unknown camera backend 'nope'" in capsys.readouterr().err


def test_every_param_of_every_backend_has_a_description():
    """`vfd backends --params` is the params reference: no param without a description, for
    every backend that loads here (built-ins and plugins)."""
    missing = []
    for s in registry.backends():
        try:
            cls = registry.load(s.kind, s.name)
        except BackendError:
            continue  # a vendor package missing here: reported by `vfd backends`
        missing += [f"{s.kind}.{s.name}: {r['name']}" for r in registry.params_reference(cls)
                    if not r["description"]]
    assert missing == []
