"""Emulator-only params: one nested model under `emulator` in every real driver (and the
Robotous plugin), the old flat keys refused with what replaced them, the nested fields in
`vfd backends --params` and in the description check."""

from __future__ import annotations

import uuid

import numpy as np
import pytest
from pydantic import Field

from tests.paths import CONFIGS
from vfd_hal import open_device, registry
from vfd_hal.config import load_config
from vfd_hal.device import ForceTorqueSensor, Params
from vfd_hal.emulation import EmulatorParams, emulates
from vfd_hal.errors import ConfigError, ParamsError

# every flat key of the earlier releases, with the hint a user must see (hand-written)
FLAT_KEYS = [
    ("arm", "pa10", {"emulate": True}, "`emulate: true` is now `emulator: {}`"),
    ("arm", "pa10", {"emulate_q0": [0.0] * 7}, "`emulate_q0` moved to `emulator: {q0: …}`"),
    ("arm", "pa10", {"emulate_watchdog_s": 0.05},
     "`emulate_watchdog_s` moved to `emulator: {watchdog_s: …}`"),
    ("arm", "pa10", {"emulate_process": True},
     "`emulate_process` moved to `emulator: {process: …}`"),
    ("ft", "ati-netcan", {"emulate": True}, "`emulate: true` is now `emulator: {}`"),
    ("ft", "ati-netcan", {"emulator_source": "shared"},
     "`emulator_source` moved to `emulator: {source: …}`"),
    ("ft", "ati-netcan", {"emulator_wrench": [0.0] * 6},
     "`emulator_wrench` moved to `emulator: {wrench: …}`"),
    ("ft", "ati-netcan", {"emulator_shared_key": "k"},
     "`emulator_shared_key` moved to `emulator: {shared_key: …}`"),
    ("laser", "lasiris", {"emulator_log": "x.log"}, "`emulator_log` moved to `emulator: {log: …}`"),
    ("camera", "photonfocus", {"emulate": True}, "`emulate: true` is now `emulator: {}`"),
    ("ft", "robotous-rft", {"emulate": False}, "`emulate: false` is no `emulator` key"),
    ("ft", "robotous-rft", {"emulator_wrench": [0.0] * 6},
     "`emulator_wrench` moved to `emulator: {wrench: …}`"),
    ("ft", "robotous-rft", {"emulator_rate_hz": 100.0},
     "`emulator_rate_hz` moved to `emulator: {rate_hz: …}`"),
]


@pytest.mark.parametrize(("kind", "backend", "flat", "hint"), FLAT_KEYS,
                         ids=[f"{b}-{next(iter(f))}" for _, b, f, _ in FLAT_KEYS])
def test_an_old_flat_key_is_refused_with_what_replaced_it(kind, backend, flat, hint):
    key = next(iter(flat))
    with pytest.raises(ParamsError) as exc:
        registry.create(kind, backend, flat)
    msg = str(exc.value)
    assert msg.startswith(f"{kind} backend {backend!r}: {key}: ")  # blamed on the key itself
    assert hint in msg
    assert "unknown parameter" not in msg


def test_an_old_flat_key_in_a_config_names_its_file_line_and_key(tmp_path):
    text = (CONFIGS / "hil.yaml").read_text()
    new = 'emulator: {process: true, watchdog_s: 0.010},'
    assert new in text
    bad = tmp_path / "old.yaml"
    bad.write_text(text.replace(new, "emulate: true, emulate_process: true,")
                   .replace("scenarios/", str(CONFIGS / "scenarios") + "/"))
    with pytest.raises(ConfigError) as exc:
        load_config(bad)
    line = next(i for i, row in enumerate(bad.read_text().splitlines(), 1)
                if "emulate: true" in row)
    assert exc.value.line == line
    assert exc.value.key == "devices.arm.params.emulate"
    assert "`emulate: true` is now `emulator: {}`" in str(exc.value)


@pytest.mark.parametrize("backend", ["ati-netcan", "robotous-rft"])
def test_emulator_with_defaults_serves_a_zero_wrench(backend):
    """`emulator: {}`: the driver against its emulator with every default (zero wrench)."""
    with open_device("ft", backend, interface="virtual", channel=f"emu-{uuid.uuid4().hex[:8]}",
                     emulator={}, timeout_s=1.0) as ft:
        assert ft.emulator is not None and ft.emulator.running
        w = ft.read()
        # within one count of either sensor's resolution (ATI 1e-6 N, RFT 1/50 N)
        assert np.all(np.abs(w.force) <= 0.02) and np.all(np.abs(w.torque) <= 1e-3)
    assert ft.emulator is None


def test_emulator_absent_or_null_is_the_real_device():
    for params in ({}, {"emulator": None}):
        p = registry.create("ft", "ati-netcan", {"interface": "virtual", **params}).params
        assert p.emulator is None and not emulates(p)
    p = registry.create("ft", "ati-netcan", {"interface": "virtual", "emulator": {}}).params
    assert p.emulator.source == "constant" and p.emulator.wrench == (0.0,) * 6
    assert emulates(p)


def test_nested_fields_keep_their_bounds():
    with pytest.raises(ParamsError, match=r"emulator\.rate_hz: Input should be less than or "
                       r"equal to 1000"):
        registry.create("ft", "robotous-rft", {"interface": "virtual",
                                               "emulator": {"rate_hz": 1001.0}})
    with pytest.raises(ParamsError, match=r"emulator\.source: Input should be 'constant' or "
                       r"'shared'"):
        registry.create("ft", "ati-netcan", {"interface": "virtual",
                                             "emulator": {"source": "random"}})
    with pytest.raises(ParamsError, match=r"emulator\.wildcard: unknown parameter"):
        registry.create("arm", "pa10", {"emulator": {"wildcard": 1}})
    with pytest.raises(ParamsError, match="emulator needs interface virtual or socketcan"):
        registry.create("ft", "robotous-rft", {"interface": "pcan", "emulator": {}})


def test_the_laser_emulator_options_need_an_emulated_line_and_no_plant(tmp_path):
    with pytest.raises(ParamsError, match="emulator: applies to emulated lines only"):
        registry.create("laser", "lasiris", {"line": "serial:/dev/ttyUSB0:rts", "emulator": {}})
    log = tmp_path / "line.log"
    laser = open_device("laser", "lasiris", line="emulated", emulator={"log": str(log)})
    assert not emulates(laser.params)  # the line spec chose the emulator: no HIL plant
    with laser:
        pass
    assert log.read_text().split()[1::2] == ["0"]  # driven off when opened, and logged


def test_hil_config_starts_its_emulators():
    loaded = load_config(CONFIGS / "hil.yaml")
    arm, ft, laser = (loaded.device_params[k] for k in ("arm", "ft", "laser"))
    assert (arm.emulator.process, arm.emulator.watchdog_s) == (True, 0.010)
    assert ft.emulator.source == "shared"
    assert emulates(arm) and emulates(ft) and not emulates(laser)


def test_backends_params_lists_the_nested_emulator_fields(capsys):
    from vfd_hal.cli.main import main

    assert main(["backends", "--params", "arm", "pa10"]) == 0
    out = capsys.readouterr().out.splitlines()
    for row in ("  emulator (PA10EmulatorParams | None; default None)",
                "  emulator.q0 (list[float] | None; default None)",
                "  emulator.watchdog_s (float; default 0.01; > 0)",
                "  emulator.process (bool; default False)"):
        assert row in out
        assert out[out.index(row) + 1].startswith("      ")  # its description
    assert not any(r.lstrip().startswith("emulate_") for r in out)

    assert main(["backends", "--params", "ft", "robotous-rft"]) == 0  # a plugin's
    out = capsys.readouterr().out
    assert "  emulator.rate_hz (float; default 200.0; > 0.0, <= 1000.0)\n" \
           "      the emulator's streaming rate, Hz" in out


def _undocumented(cls) -> list[str]:
    return [r["name"] for r in registry.params_reference(cls) if not r["description"]]


def test_the_description_check_sees_a_nested_field_without_one():
    class QuietEmulator(EmulatorParams):
        rate_hz: float = Field(10.0, gt=0)  # no description

    class QuietParams(Params):
        port: int = Field(1, description="a port")
        emulator: QuietEmulator | None = Field(None, description="the emulator")

    class QuietFt(ForceTorqueSensor):
        Params = QuietParams

        def _read(self):
            raise NotImplementedError

    assert _undocumented(QuietFt) == ["emulator.rate_hz"]


def test_every_emulator_field_of_every_driver_has_a_description():
    for kind, backend in (("arm", "pa10"), ("ft", "ati-netcan"), ("laser", "lasiris"),
                          ("camera", "photonfocus"), ("ft", "robotous-rft")):
        cls = registry.load(kind, backend)
        names = [r["name"] for r in registry.params_reference(cls)]
        assert "emulator" in names and not any(n.startswith("emulate_") for n in names)
        assert _undocumented(cls) == [], backend
