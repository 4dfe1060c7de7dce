"""The data files of `vfd analyze` get the configs' hardening: only regular files of bounded
size are read (a FIFO or /dev/zero never blocks or fills memory), and a malformed file is
refused with exit 2 and FILE:LINE, never a traceback."""

from __future__ import annotations

import os

import pytest

from vfd_hal.cli.analyze_force import MAX_CSV_BYTES, read_force_csv
from vfd_hal.cli.main import main

ROWS = "t,fz\n" + "".join(f"{i / 1000:.3f},{10 + (i % 3) * 0.1:.2f}\n" for i in range(50))


def _special(tmp_path, kind: str):
    p = tmp_path / f"in.{kind}"
    if kind == "fifo":
        os.mkfifo(p)
    elif kind == "dir":
        p.mkdir()
    elif kind == "zero":
        p.symlink_to("/dev/zero")
    elif kind == "huge":  # sparse: nothing is written, the size alone refuses it
        with open(p, "wb") as f:
            f.truncate(MAX_CSV_BYTES + 1)
    return p


@pytest.mark.parametrize("kind, words", [("fifo", "FIFO"), ("dir", "directory"),
                                         ("zero", "character device"), ("huge", "limit")])
@pytest.mark.parametrize("what", ["force", "laser"])
def test_special_files_are_refused_without_reading(tmp_path, capsys, what, kind, words):
    p = _special(tmp_path, kind)
    assert main(["analyze", what, str(p)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"vfd: error: {p}: ") and words in err and "Traceback" not in err


@pytest.mark.parametrize("content, line, words", [
    (ROWS.replace("0.010,", "0.0\xe9,", 1).encode("latin-1"), 12, "not UTF-8"),
    (ROWS.encode() + b'0.9,"' + b"1" * 200_000 + b'"\n', 52, "not CSV"),
    (ROWS.replace("0.010,10.10", "0.010,inf").encode(), 12, "not finite"),
])
def test_malformed_csv_names_the_line(tmp_path, capsys, content, line, words):
    p = tmp_path / "f.csv"
    p.write_bytes(content)
    assert main(["analyze", "force", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"vfd: error: {p}:{line}: ") and words in err, err


def test_a_utf8_bom_before_the_header_is_allowed(tmp_path):
    p = tmp_path / "bom.csv"
    p.write_bytes(b"\xef\xbb\xbf" + ROWS.encode())
    t, f, names = read_force_csv(p)
    assert names == ("fz",) and len(t) == 50 and t[1] == pytest.approx(0.001)
    assert f[:3, 0].tolist() == pytest.approx([10.0, 10.1, 10.2])


@pytest.mark.parametrize("value", ["inf", "nan", "-5", "0"])
def test_threshold_must_be_finite_and_positive(tmp_path, capsys, value):
    p = tmp_path / "f.csv"
    p.write_text(ROWS)
    with pytest.raises(SystemExit) as info:
        main(["analyze", "force", str(p), "--threshold", value])
    assert info.value.code == 2
    assert "--threshold" in capsys.readouterr().err
