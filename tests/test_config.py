"""Cell-config validation: errors name the file, the line and the key path."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from vfd_hal.cli.main import main
from vfd_hal.config import load_config
from vfd_hal.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]

GOOD = """\
cell: t1
clock: sim
seed: 3
scenario: {scenario}
devices:
  arm:    {{backend: mock, rate_hz: 500}}
  ft:     {{backend: mock, rate_hz: 1000}}
  camera: {{backend: mock, rate_hz: 100, params: {{width: 320, height: 240}}}}
  laser:  {{backend: mock, rate_hz: 10}}
"""


def write(tmp_path: Path, text: str, name: str = "cell.yaml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def scenario_path() -> str:
    return str(ROOT / "configs" / "scenarios" / "step_3mm.yaml")


def test_good_config_loads_and_resolves_relative_scenario(tmp_path):
    (tmp_path / "sc").mkdir()
    (tmp_path / "sc" / "s.yaml").write_text(Path(scenario_path()).read_text())
    cfg = load_config(write(tmp_path, GOOD.format(scenario="sc/s.yaml")))
    assert cfg.scenario_path == (tmp_path / "sc" / "s.yaml").resolve()
    assert cfg.model.devices.camera.params == {"width": 320, "height": 240}
    assert cfg.device_params["camera"].width == 320


@pytest.mark.parametrize("edit, line, key, words", [
    # unknown top-level key
    (lambda s: s + "colour: blue\n", 10, "colour", "unknown key"),
    # a rate that must be positive
    (lambda s: s.replace("rate_hz: 1000", "rate_hz: -5"), 7, "devices.ft.rate_hz",
     "greater than or equal to 0.1"),
    # a backend that does not exist
    (lambda s: s.replace("ft:     {backend: mock", "ft:     {backend: nosuch"), 7,
     "devices.ft.backend", "unknown ft backend 'nosuch'"),
    # an unknown backend parameter
    (lambda s: s.replace("width: 320", "widht: 320"), 8, "devices.camera.params.widht",
     "unknown key"),
    # a parameter of the wrong type
    (lambda s: s.replace("width: 320", "width: wide"), 8, "devices.camera.params.width",
     "integer"),
    # a missing device
    (lambda s: s.replace("  laser:  {backend: mock, rate_hz: 10}\n", ""), 5, "devices.laser",
     "required key is missing"),
    # a bad clock
    (lambda s: s.replace("clock: sim", "clock: fast"), 2, "clock", "'sim' or 'wall'"),
])
def test_broken_configs_name_file_line_and_key(tmp_path, edit, line, key, words):
    path = write(tmp_path, edit(GOOD.format(scenario=scenario_path())))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}:{line}: {key}: "), msg
    assert words in msg


def test_missing_scenario_and_bad_yaml(tmp_path):
    path = write(tmp_path, GOOD.format(scenario="nowhere.yaml"))
    with pytest.raises(ConfigError,
                       match=r"cell.yaml:4: scenario: scenario file .*nowhere.yaml: no such file"):
        load_config(path)
    bad = write(tmp_path, "cell: t1\ndevices: [arm\n", "bad.yaml")
    with pytest.raises(ConfigError, match=r"bad.yaml:3: invalid YAML"):
        load_config(bad)


def test_scenario_errors_point_into_the_scenario_file(tmp_path):
    sc = tmp_path / "s.yaml"
    sc.write_text(Path(scenario_path()).read_text().replace("height_mm: 3.0", "height_mm: 0"))
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, GOOD.format(scenario="s.yaml")))
    assert str(info.value).startswith(f"{sc}:")
    assert "surface.discontinuity" in str(info.value) and "non-zero height_mm" in str(info.value)


def test_force_limits_must_be_ordered(tmp_path):
    text = GOOD.format(scenario=scenario_path()) + "safety: {force_warn_n: 50, force_stop_n: 40}\n"
    with pytest.raises(ConfigError, match=r":10: safety.force_stop_n: must be > force_warn_n"):
        load_config(write(tmp_path, text))


def test_vfd_check_exit_codes(tmp_path, capsys):
    assert main(["check", str(ROOT / "configs" / "mock.yaml")]) == 0
    assert "ok" in capsys.readouterr().out
    bad = write(tmp_path, GOOD.format(scenario=scenario_path()).replace("rate_hz: 500",
                                                                         "rate_hz: 0"))
    assert main(["check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}:6: devices.arm.rate_hz: " in err


SHIPPED = sorted((ROOT / "configs").glob("*.yaml"))
SCENARIOS = sorted((ROOT / "configs" / "scenarios").rglob("*.yaml"))


def test_the_shipped_files_are_found():
    names = {p.name for p in SHIPPED}
    assert {"mock.yaml", "sim.yaml", "hil.yaml", "cell.yaml"} <= names
    assert len(SCENARIOS) >= 20


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_shipped_configs_validate(path, capsys):
    load_config(path)
    assert main(["check", str(path)]) == 0
    assert f"{path}: ok" in capsys.readouterr().out


@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_shipped_scenarios_validate(path):
    from vfd_hal.scenario import load_scenario

    sc = load_scenario(path)
    assert sc.path_duration_s > 0


# --------------------------------------------------------------------------- YAML semantics


def _load(tmp_path, text: str, name: str = "f.yaml"):
    from vfd_hal.yamlio import load_yaml

    p = tmp_path / name
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return load_yaml(p)


def test_scalars_follow_the_yaml_1_2_core_schema(tmp_path):
    data, _ = _load(tmp_path, "a: 1e-3\nb: 2E+2\nc: no\nd: yes\ne: 017\nf: 0x1F\ng: 0o17\n"
                              "h: True\ni: ~\nj: 2024-01-01\nk: .5\nl: -.inf\nm: '12'\n")
    assert data == {"a": 0.001, "b": 200.0, "c": "no", "d": "yes", "e": 17, "f": 31, "g": 15,
                    "h": True, "i": None, "j": "2024-01-01", "k": 0.5, "l": float("-inf"),
                    "m": "12"}


def test_a_utf8_bom_at_the_start_is_allowed(tmp_path):
    data, loc = _load(tmp_path, b"\xef\xbb\xbfcell: c1\nseed: 2\n")
    assert data == {"cell": "c1", "seed": 2} and loc.line(("seed",)) == 2


def test_anchors_and_merge_keys_within_bounds_work_and_keep_lines(tmp_path):
    text = ("base: &dev {backend: mock, rate_hz: 500}\n"
            "devices:\n"
            "  arm:\n"
            "    <<: *dev\n"
            "    rate_hz: 250\n"
            "  ft: *dev\n")
    data, loc = _load(tmp_path, text)
    assert data["devices"]["arm"] == {"backend": "mock", "rate_hz": 250}
    assert data["devices"]["ft"] == {"backend": "mock", "rate_hz": 500}
    assert loc.line(("devices", "arm", "rate_hz")) == 5      # the mapping's own key wins
    assert loc.line(("devices", "arm", "backend")) == 1      # merged in from the anchor
    assert loc.line(("devices", "ft", "rate_hz")) == 1


def test_duplicate_keys_name_both_lines(tmp_path):
    with pytest.raises(ConfigError) as info:
        _load(tmp_path, "cell: a\nsafety:\n  watchdog_ms: 50\n  force_warn_n: 3\n"
                        "  watchdog_ms: 5\n")
    e = info.value
    assert (e.line, e.key) == (5, "safety.watchdog_ms")
    assert "first at line 3, again at line 5" in e.detail


def test_alias_expansion_is_bounded_but_moderate_reuse_is_not(tmp_path):
    from vfd_hal.yamlio import MAX_NODES

    fan = 10  # 10 + 10² + … nodes: levels 4 fit, level 5 is over 20 000
    lines = ["l0: &l0 [" + ", ".join(["x"] * fan) + "]"]
    for i in range(1, 5):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * fan) + "]")
    assert MAX_NODES < fan ** 5
    with pytest.raises(ConfigError, match="counting every alias"):
        _load(tmp_path, "\n".join(lines) + "\n")
    data, _ = _load(tmp_path, "\n".join(lines[:4]) + "\n")  # 11 110 nodes
    assert len(data["l3"]) == fan and len(data["l3"][0][0]) == fan


def test_calibration_files_written_by_vfd_read_back(tmp_path):
    from vfd_hal.calibration import (
        NOMINAL,
        CameraCalibration,
        load_calibration,
        save_calibration,
    )

    cam = CameraCalibration(width=320, height=240, fx=400.0, fy=401.0, cx=159.5, cy=119.5,
                            distortion=(1e-5, -2.5e-7, 0.0, 0.0, 3e-9),
                            reprojection_error_px=0.11)
    cal = NOMINAL.model_copy(update={"camera": cam})
    path = save_calibration(cal, tmp_path / "cam.yaml", command="vfd calibrate camera",
                            residual_px=0.25, note="no")
    back = load_calibration(path)
    assert back.camera == cam and back.laser == NOMINAL.laser
    assert back.source["note"] == "no" and back.source["residual_px"] == 0.25


# --------------------------------------------------------------------------- bounds


def _good(tmp_path, extra: str = "") -> Path:
    """GOOD with `extra` lines (a `seed:` line in them replaces GOOD's, on line 3)."""
    text = GOOD.format(scenario=scenario_path())
    seed = next((ln for ln in extra.splitlines() if ln.startswith("seed:")), None)
    if seed:
        text, extra = text.replace("seed: 3", seed), extra.replace(seed + "\n", "")
    return write(tmp_path, text + extra)


@pytest.mark.parametrize("extra, key, words", [
    ("safety: {watchdog_ms: 10}\n", "safety.watchdog_ms", "command period (10 ms"),
    ("controller: {rate_hz: 20}\nsafety: {watchdog_ms: 40}\n", "safety.watchdog_ms",
     "(50 ms at controller.rate_hz 20)"),
    ("safety: {max_linear_mps: 0.005}\n", "safety.max_linear_mps", "path speed (0.01 m/s"),
    ("safety: {estop_key: 'vfd/**'}\n", "safety.estop_key", "one literal key segment"),
    ("duration_s: 3601\n", "duration_s", "less than or equal to 3600"),
    ("seed: 4294967296\n", "seed", "less than or equal to 4294967295"),
])
def test_cross_checks_and_bounds(tmp_path, extra, key, words):
    with pytest.raises(ConfigError) as info:
        load_config(_good(tmp_path, extra))
    assert info.value.key == key and words in info.value.detail, str(info.value)
    expected = {"seed": 3, "safety.watchdog_ms": extra.count("\n") + 9}.get(key, 10)
    assert info.value.line == expected


def _numeric(annotation) -> bool:
    import typing

    if annotation is bool:
        return False
    if annotation in (int, float):
        return True
    return any(_numeric(a) for a in typing.get_args(annotation) if a is not Ellipsis)


def test_every_number_of_the_sub_sections_has_a_bound():
    """A field added to the detector's or the controller's models needs its cell bound."""
    from vfd_hal import config
    from vfd_hal.control.visual_force import ControlConfig
    from vfd_hal.fusion.force import ForceDetectorConfig
    from vfd_hal.fusion.gate import GateConfig
    from vfd_hal.fusion.light import LightConfig
    from vfd_hal.fusion.tracking import LineMapConfig

    for model, bounds in ((ControlConfig, config.CONTROL_BOUNDS),
                          (LineMapConfig, config.LINE_MAP_BOUNDS),
                          (ForceDetectorConfig, config.FORCE_BOUNDS),
                          (GateConfig, config.GATE_BOUNDS), (LightConfig, config.LIGHT_BOUNDS)):
        numeric = {n for n, f in model.model_fields.items() if _numeric(f.annotation)}
        assert numeric == set(bounds), model.__name__
        for name, (low, high) in bounds.items():
            assert low < high, name
            default = model.model_fields[name].default
            for v in default if isinstance(default, (list, tuple)) else [default]:
                assert v is None or low <= v <= high, (model.__name__, name, v)


def test_limits_at_their_bounds_are_accepted(tmp_path):
    cfg = load_config(_good(tmp_path, "seed: 4294967295\nduration_s: 3600\n"
                                      "controller: {rate_hz: 10000}\n"
                                      "safety: {watchdog_ms: 1000, max_linear_mps: 1.0, "
                                      "force_warn_n: 499, force_stop_n: 500, estop_key: e-1_X}\n"))
    assert cfg.model.seed == 2**32 - 1 and cfg.model.safety.estop_key == "e-1_X"


def test_a_scenario_path_longer_than_an_hour_is_refused(tmp_path):
    from vfd_hal.scenario import load_scenario

    sc = tmp_path / "slow.yaml"
    sc.write_text(Path(scenario_path()).read_text().replace("speed_mps: 0.01", "speed_mps: 1e-5"))
    with pytest.raises(ConfigError, match=r"path.speed_mps: Input should be greater"):
        load_scenario(sc)
    sc.write_text(Path(scenario_path()).read_text().replace("speed_mps: 0.01",
                                                            "speed_mps: 0.0001")
                  .replace("end_m: [0.015, 0.0]", "end_m: [1.9, 0.0]"))
    with pytest.raises(ConfigError, match=r"path.speed_mps: the path of 1.95 m would take"):
        load_scenario(sc)


# --------------------------------------------------------------------------- vfd run options


@pytest.mark.parametrize("option, endpoint, words", [
    ("--listen", "tcp/10.0.0.1:7447", "not loopback"),
    ("--listen", "tcp/127.0.0.1:99999", "port 99999"),
    ("--connect", "vsock/VMADDR_CID_ANY:7447", "vsock"),
    ("--connect", "tcp/127.0.0.1", "has no port"),
])
def test_run_endpoint_errors_name_the_option(tmp_path, capsys, option, endpoint, words):
    rc = main(["run", str(_good(tmp_path)), option, endpoint, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith(f"vfd: error: {option}: endpoint {endpoint!r}"), err
    assert words in err and "transport." not in err
    assert not (tmp_path / "o").exists()
