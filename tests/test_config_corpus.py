"""A seeded corpus of broken cell configs, scenarios and calibration files through `vfd check`
(in process): every one is refused with exit code 2 and one `vfd: error:` line naming the
file, the line and the key, never a traceback, and none of them hangs.

The cases come from three valid files written out in full (every default spelt), so that
every numeric field, every mapping and every key is reachable:
- every number set to 1e300, to -1 (unless the quantity is signed) and to one seeded pick of
  NaN, ±inf, a quoted number, a 10 kB digit string, a boolean, a list or a mapping;
- at every mapping: an unknown key, the last key written twice, the mapping replaced by a
  scalar;
- whole-file faults: alias bombs and self-referencing anchors, deep nesting, files over the
  size limit, FIFOs, /dev/zero, directories, non-UTF-8 bytes, UTF-16, stray byte-order
  marks, tabs, NUL and control characters, several documents.
Expected lines come from where the case put the fault, or from stock PyYAML's composer.
"""

from __future__ import annotations

import contextlib
import copy
import importlib
import io
import os
import random
import re
import signal
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml

from tests.paths import CONFIGS, SCENARIO
from vfd_hal.calibration import (
    NOMINAL,
    CameraCalibration,
    LaserCalibration,
    RigidTransform,
)
from vfd_hal.cli.main import main

SEED = 13
MARK = "__MUT__"
SIGNED = {"point_m", "center_m", "start_m", "end_m", "robot_base_m", "bias_n", "direction_deg",
          "height_mm", "angle_deg", "laser_side", "translation_m", "rotation_xyzw", "rpy_deg",
          "apex_m", "axis", "cx", "cy", "distortion", "laser_offset_m", "laser_axis",
          "contact_point_px"}
GENERIC = [".nan", ".inf", "-.inf", "1e400", "'12'", "'" + "9" * 10_000 + "'", "true",
           "[1, 2]", "{a: 1}"]


# --------------------------------------------------------------------------- the valid bases


def _cell_base() -> dict:
    data = yaml.safe_load((CONFIGS / "mock.yaml").read_text())
    data.update(scenario="scenario.yaml", calibration=["calib.yaml"], duration_s=5.0)
    from vfd_hal.config import CellConfig

    full = CellConfig.model_validate(data).model_dump(mode="json", exclude_none=True)
    # the camera's params spelt out (the backend fills the rest)
    full["devices"]["camera"]["params"].update(cx=159.5, cy=119.5)
    return full


def _scenario_base() -> dict:
    from vfd_hal.scenario import load_scenario

    sc = load_scenario(SCENARIO)
    return sc.model_dump(mode="json", exclude_none=True)


def _calibration_base() -> dict:
    cal = NOMINAL.model_copy(update={
        "camera": CameraCalibration(width=320, height=240, fx=400.0, fy=400.0, cx=159.5,
                                    cy=119.5, distortion=(0.01, -0.02, 0.0, 0.0, 0.0),
                                    reprojection_error_px=0.1),
        "hand_eye": RigidTransform(translation_m=(0.03, 0.0, 0.035),
                                   rotation_xyzw=(0.0, 0.0, 0.0, 1.0)),
        "tool": RigidTransform(translation_m=(0.0, 0.0, 0.235), rpy_deg=(0.0, 0.0, 0.0)),
        "laser": LaserCalibration(apex_m=(0.0, 0.1, 0.0), axis=(0.0, -0.45, 0.89),
                                  residual_px=(0.1,) * 7),
    })
    data = cal.model_dump(mode="json", exclude_none=True)
    data.pop("source")
    return data


BASES = {"cell.yaml": _cell_base(), "scenario.yaml": _scenario_base(),
         "calib.yaml": _calibration_base()}


def dump(data) -> str:
    return yaml.dump(data, Dumper=getattr(yaml, "CSafeDumper", yaml.SafeDumper),
                     default_flow_style=False, sort_keys=False, width=10_000)


BASE_TEXTS = {name: dump(base) for name, base in BASES.items()}


# --------------------------------------------------------------------------- cases


@dataclass
class Case:
    id: str
    target: str                                 # the file whose fault is reported
    files: dict[str, bytes | str] = field(default_factory=dict)  # overrides of the bases
    line: int | None = None                     # expected line (None: check only "file:N:")
    key: str | None = None                      # expected key path (dotted)
    key_or_parent: tuple | None = None          # the mutated path: report it or its parent
    words: tuple[str, ...] = ()
    lineless: bool = False                      # a fault of the file itself: "file: message"


def _leaves(data, path=()):
    if isinstance(data, dict):
        for k, v in data.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            yield from _leaves(v, path + (i,))
    else:
        yield path, data


def _mappings(data, path=()):
    if isinstance(data, dict):
        yield path, data
        for k, v in data.items():
            yield from _mappings(v, path + (k,))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            yield from _mappings(v, path + (i,))


def _copy(data):
    return copy.deepcopy(data)


def _get(data, path):
    for p in path:
        data = data[p]
    return data


def _set(data, path, value):
    _get(data, path[:-1])[path[-1]] = value


def _dotted(path) -> str:
    return ".".join(map(str, path))


def _with_mark(name: str, path: tuple, snippet: str) -> tuple[str, int]:
    """The base `name` with the value at `path` (or a new key `path[-1]`) spelt `snippet`;
    and the line it is on."""
    data = _copy(BASES[name])
    _set(data, path, MARK)
    text = dump(data)
    line = text[:text.index(MARK)].count("\n") + 1
    return text.replace(MARK, snippet), line


def _stock_line(text: str, path: tuple) -> int:
    """Line of the key (or list item) at `path` by stock PyYAML (an oracle independent of
    vfd_hal.yamlio)."""
    node = yaml.compose(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    line = 1
    for p in path:
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                if k.value == p:
                    line, node = k.start_mark.line + 1, v
                    break
        else:
            node = node.value[p]
            line = node.start_mark.line + 1
    return line


def value_cases(rng: random.Random) -> list[Case]:
    cases = []
    for name, base in BASES.items():
        for path, value in _leaves(base):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            in_params = "params" in path  # the backend's own bounds: only generic faults
            named = next(p for p in reversed(path) if isinstance(p, str))
            kinds = [rng.choice(GENERIC)]
            if not in_params:
                kinds.append("1e300")
                if named not in SIGNED:
                    kinds.append("-1")
            for kind in kinds:
                text, line = _with_mark(name, path, kind)
                cases.append(Case(f"{name}:{_dotted(path)}={kind[:12]}", name, {name: text},
                                  line=line, key_or_parent=path))
    return cases


def mapping_cases(rng: random.Random) -> list[Case]:
    cases = []
    for name, base in BASES.items():
        for path, mapping in _mappings(base):
            if path:
                text, line = _with_mark(name, path, rng.choice(["5", "[1, 2]", "'text'"]))
                cases.append(Case(f"{name}:{_dotted(path)}:not-a-mapping", name, {name: text},
                                  line=line, key=_dotted(path)))
            text, line = _with_mark(name, path + ("zz_unknown",), "1")
            cases.append(Case(f"{name}:{_dotted(path)}:unknown-key", name, {name: text},
                              line=line, key=_dotted(path + ("zz_unknown",)),
                              words=("unknown key",)))
            if mapping:
                cases.append(_duplicate_case(name, path, list(mapping)[-1]))
    return cases


def _duplicate_case(name: str, path: tuple, last: str) -> Case:
    """The mapping's last key and its block written a second time right after it."""
    data = _copy(BASES[name])
    mapping = _get(data, path)
    mapping[MARK] = mapping.pop(last)
    lines = dump(data).splitlines()
    first = next(i for i, ln in enumerate(lines) if MARK in ln)
    lines[first] = lines[first].replace(MARK, last)
    indent = len(lines[first]) - len(lines[first].lstrip(" -"))
    end = first + 1
    while end < len(lines):
        ln = lines[end]
        ind = len(ln) - len(ln.lstrip(" "))
        if ind > indent or (ind == indent and ln.lstrip().startswith("- ")
                            and not lines[first].lstrip().startswith("- ")):
            end += 1
        else:
            break
    block = lines[first:end]
    if block[0].lstrip().startswith("- "):  # the key opens a list item: repeat it without "-"
        block = [block[0].replace("- ", "  ", 1)] + block[1:]
    lines[end:end] = block
    return Case(f"{name}:{_dotted(path)}:duplicate-{last}", name,
                {name: "\n".join(lines) + "\n"}, line=end + 1, key=_dotted(path + (last,)),
                words=(f"first at line {first + 1}", f"again at line {end + 1}"))


def _bomb(rng: random.Random) -> str:
    fan, levels = rng.randint(5, 12), rng.randint(5, 9)
    out = [f"a0: &a0 [{', '.join(['lol'] * fan)}]"]
    for i in range(1, levels):
        out.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * fan)}]")
    return "\n".join(out) + "\n"


def _deep(rng: random.Random) -> str:
    depth = rng.randint(33, 20_000)
    kind = rng.choice(["list", "map", "mixed"])
    if kind == "list":
        return "devices: " + "[" * depth + "]" * depth + "\n"
    if kind == "map":
        return "devices: " + "{a: " * depth + "1" + "}" * depth + "\n"
    return "devices: " + "[{a: " * (depth // 2) + "1" + "}]" * (depth // 2) + "\n"


def file_cases(rng: random.Random) -> list[Case]:
    good = BASE_TEXTS["cell.yaml"]
    lines = good.splitlines(keepends=True)
    cases = [
        Case("bomb", "cell.yaml", {"cell.yaml": _bomb(rng)}, words=("alias",)),
        Case("self-alias-list", "cell.yaml", {"cell.yaml": "devices: &x [1, *x]\n"}, line=1,
             words=("contains it",)),
        Case("self-alias-map", "cell.yaml", {"cell.yaml": "cell: c\ndevices: &d {arm: *d}\n"},
             line=2, words=("contains it",)),
        Case("undefined-alias", "cell.yaml", {"cell.yaml": good + "x: *nowhere\n"},
             line=len(lines) + 1),
        Case("many-values", "cell.yaml",
             {"cell.yaml": "devices: [" + ", ".join(["0"] * 30_000) + "]\n"}, line=1,
             words=("values",)),
        Case("over-size-comment", "cell.yaml", {"cell.yaml": good + "#" * (2 << 20) + "\n"},
             lineless=True, words=("limit",)),
        Case("over-size-list", "cell.yaml",
             {"cell.yaml": "x:\n" + "- 1\n" * (10 << 18)}, lineless=True, words=("limit",)),
        Case("fifo", "cell.yaml", {"cell.yaml": "FIFO"}, lineless=True, words=("FIFO",)),
        Case("directory", "cell.yaml", {"cell.yaml": "DIR"}, lineless=True,
             words=("directory",)),
        Case("dev-zero", "cell.yaml", {"cell.yaml": "->/dev/zero"}, lineless=True,
             words=("character device",)),
        Case("missing", "cell.yaml", {"cell.yaml": "ABSENT"}, lineless=True,
             words=("no such file",)),
        Case("empty", "cell.yaml", {"cell.yaml": ""}, line=1),
        Case("top-level-list", "cell.yaml", {"cell.yaml": "- a\n- b\n"}, line=1),
        Case("two-documents", "cell.yaml", {"cell.yaml": good + "---\ncell: x\n"},
             line=len(lines) + 1, words=("document",)),
        Case("utf16", "cell.yaml", {"cell.yaml": good.encode("utf-16")}, line=1,
             words=("UTF-16",)),
        Case("scenario-fifo", "cell.yaml", {"scenario.yaml": "FIFO"},
             line=_stock_line(good, ("scenario",)), key="scenario", words=("FIFO",)),
        Case("scenario-dir", "cell.yaml", {"scenario.yaml": "DIR"},
             line=_stock_line(good, ("scenario",)), key="scenario", words=("directory",)),
        Case("scenario-dev-zero", "cell.yaml", {"scenario.yaml": "->/dev/zero"},
             line=_stock_line(good, ("scenario",)), key="scenario"),
        Case("calibration-fifo", "cell.yaml", {"calib.yaml": "FIFO"},
             line=_stock_line(good, ("calibration", 0)), key="calibration.0"),
        Case("calibration-missing", "cell.yaml", {"calib.yaml": "ABSENT"},
             line=_stock_line(good, ("calibration", 0)), key="calibration.0"),
        Case("scenario-bomb", "scenario.yaml", {"scenario.yaml": _bomb(rng)}),
        Case("calibration-deep", "calib.yaml", {"calib.yaml": _deep(rng)}),
    ]
    for i in range(4):
        cases.append(Case(f"deep-{i}", "cell.yaml", {"cell.yaml": _deep(rng)}))
    for _ in range(6):  # a stray byte in a random line: bad UTF-8, NUL, control, BOM, tab
        n = rng.randrange(1, len(lines))
        what, byte = rng.choice([("utf8", b"\xe9"), ("utf8", b"\xff\xfe"), ("nul", b"\x00"),
                                 ("ctrl", b"\x07"), ("bom", "\ufeff".encode()),
                                 ("tab", b"\t")])
        raw = [ln.encode() for ln in lines]
        if what == "tab":  # a tab where the indentation was
            body = raw[n].lstrip(b" ")
            if len(body) == len(raw[n]):
                body = b"  " + body
            raw[n] = b"\t" + body
        else:
            at = rng.randrange(len(raw[n]) - 1)
            raw[n] = raw[n][:at] + byte + raw[n][at:]
        name = rng.choice(["cell.yaml", "scenario.yaml", "calib.yaml"])
        if name != "cell.yaml":  # the same fault in a referenced file
            other = BASE_TEXTS[name].splitlines(keepends=True)
            n = rng.randrange(1, len(other))
            raw = [ln.encode() for ln in other]
            raw[n] = b"\t" + raw[n].lstrip(b" ") if what == "tab" else byte + raw[n]
        cases.append(Case(f"{what}-{name}-line{n + 1}", name, {name: b"".join(raw)},
                          line=n + 1))
    return cases


def special_value_cases() -> list[Case]:
    """Values the probes found accepted: keys, seeds, endpoints, strict booleans."""
    cases = []
    specs = [
        (("safety", "estop_key"), ["''", "'**'", "'a/b'", "'$*'", "' x'", "'" + "x" * 65 + "'",
                                   "'é'", "5", "~"]),
        (("cell",), ["''", "'c/1'", "'*'", "'a b'", "7"]),
        (("seed",), ["-1", str(2**32), str(2**64), "1.5", "'1'", "true"]),
        (("transport", "allow_remote"), ["'yes'", "yes", "1", "'true'", "on"]),
        (("safety", "watchdog_ms"), ["5", "1e9"]),  # ≤ the controller's 10 ms period; too long
        (("devices", "arm", "rate_hz"), ["1e9", "1e-300"]),
    ]
    for path, snippets in specs:
        for s in snippets:
            text, line = _with_mark("cell.yaml", path, s)
            cases.append(Case(f"special:{_dotted(path)}={s[:12]}", "cell.yaml",
                              {"cell.yaml": text}, line=line, key=_dotted(path)))
    for field_name in ("listen", "connect"):
        for e in ["tcp/127.0.0.1:99999", "tcp/127.0.0.1:0", "vsock/VMADDR_CID_ANY:7447",
                  "vsock/1:7447", "serial//dev/ttyUSB0", "tcp/0.0.0.0:7447",
                  "udp/224.0.0.224:7446", "tcp/example.com:7447", "tcp/::1:7447",
                  "carrier-pigeon/127.0.0.1:1", "tcp/127.0.0.1", "127.0.0.1:7447",
                  "tcp/127.0.0.1:٣"]:
            text, line = _with_mark("cell.yaml", ("transport", field_name), f"['{e}']")
            cases.append(Case(f"endpoint:{field_name}={e}", "cell.yaml", {"cell.yaml": text},
                              line=line, key=f"transport.{field_name}.0"))
    return cases


_rng = random.Random(SEED)
CASES = value_cases(_rng) + mapping_cases(_rng) + file_cases(_rng) + special_value_cases()


# --------------------------------------------------------------------------- running them


@pytest.fixture(scope="module")
def shared(tmp_path_factory) -> Path:
    """The valid scenario and calibration files, written once: a case's cell config names
    them unless the case brings its own (fewer files: the disk is shared and slow)."""
    d = tmp_path_factory.mktemp("bases")
    for name in ("scenario.yaml", "calib.yaml"):
        (d / name).write_text(BASE_TEXTS[name])
    return d


def _materialise(tmp_path: Path, case: Case, shared: Path) -> Path:
    files = dict(case.files)
    cell = files.pop("cell.yaml", BASE_TEXTS["cell.yaml"])
    for name in ("scenario.yaml", "calib.yaml"):
        if name not in files and isinstance(cell, str):  # same lines, another folder
            cell = cell.replace(f"scenario: {name}\n", f"scenario: {shared / name}\n")
            cell = cell.replace(f"- {name}\n", f"- {shared / name}\n")
    files["cell.yaml"] = cell
    for name, content in files.items():
        p = tmp_path / name
        if content == "FIFO":
            os.mkfifo(p)
        elif content == "DIR":
            p.mkdir()
        elif content == "ABSENT":
            pass
        elif isinstance(content, str) and content.startswith("->"):
            p.symlink_to(content[2:])
        else:
            p.write_bytes(content if isinstance(content, bytes) else content.encode())
    return tmp_path / "cell.yaml"


class _Hang(Exception):
    pass


@contextlib.contextmanager
def _deadline(seconds: float):
    """Raise _Hang in the main thread if the block runs longer (a generous bound)."""
    def alarm(signum, frame):
        raise _Hang(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@pytest.fixture(autouse=True, scope="module")
def _one_parser():
    """`main` builds its argument parser on each call (5 ms); build it once for the corpus."""
    cli = importlib.import_module("vfd_hal.cli.main")
    parser = cli.build_parser()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cli, "build_parser", lambda: parser)
        yield


def check(path: Path) -> tuple[int, str]:
    err = io.StringIO()
    with _deadline(30.0), contextlib.redirect_stderr(err), \
            contextlib.redirect_stdout(io.StringIO()):
        rc = main(["check", str(path)])
    return rc, err.getvalue()


def test_the_bases_are_valid(tmp_path, shared):
    """The corpus starts from files that pass (else a refusal would prove nothing), in both
    layouts: beside the cell config and in the shared folder."""
    rc, err = check(_materialise(tmp_path, Case("base", "cell.yaml"), shared))
    assert rc == 0, err
    local = tmp_path / "local"
    local.mkdir()
    rc, err = check(_materialise(local, Case("base", "cell.yaml", {
        "scenario.yaml": BASE_TEXTS["scenario.yaml"], "calib.yaml": BASE_TEXTS["calib.yaml"]}),
        shared))
    assert rc == 0, err


def test_the_corpus_reaches_every_kind_of_fault():
    ids = [c.id for c in CASES]
    assert len(CASES) > 400
    for word in ("=.nan", "=1e300", "=-1", ":unknown-key", ":duplicate-", ":not-a-mapping",
                 "bomb", "deep-", "fifo", "dev-zero", "utf16", "endpoint:"):
        assert any(word in i for i in ids), word


@pytest.mark.parametrize("case", CASES, ids=[c.id[:90] for c in CASES])
def test_broken_file_refused_with_file_line_and_key(tmp_path, shared, case):
    path = _materialise(tmp_path, case, shared)
    rc, err = check(path)
    assert rc == 2, f"exit {rc}: {err[:500]}"
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vfd: error: "), err[:500]
    msg = lines[0][len("vfd: error: "):]
    target = str(tmp_path / case.target)
    if case.lineless:
        assert msg.startswith(f"{target}: "), msg[:300]
        assert not re.match(re.escape(target) + r":\d+:", msg)
    else:
        m = re.match(re.escape(target) + r":(\d+): (?:([^\s:]+): )?", msg)
        assert m, msg[:300]
        line, key = int(m.group(1)), m.group(2)
        if case.key_or_parent is not None:
            path_ = case.key_or_parent
            allowed = {_dotted(path_), _dotted(path_[:-1])}
            assert key in allowed, msg[:300]
            text = (tmp_path / case.target).read_text()
            parts = tuple(int(p) if p.isdigit() else p for p in key.split("."))
            assert line == _stock_line(text, parts), msg[:300]
        else:
            if case.line is not None:
                assert line == case.line, msg[:300]
            if case.key is not None:
                assert key == case.key, msg[:300]
    for w in case.words:
        assert w in msg, msg[:300]


def test_a_fifo_that_a_writer_holds_open_is_still_refused_at_once(tmp_path):
    """Not reading a FIFO is decided by stat, not by a read that might block."""
    fifo = tmp_path / "cell.yaml"
    os.mkfifo(fifo)
    fd = os.open(fifo, os.O_RDWR | os.O_NONBLOCK)  # a writer that never writes
    try:
        rc, err = check(fifo)
    finally:
        os.close(fd)
    assert rc == 2 and "FIFO" in err
