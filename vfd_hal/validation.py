"""Input hardening shared by every file the project reads (configs, scenarios, calibration
files, backend params, the CSV of `vfd analyze`).

* `read_regular_file(path, max_bytes, error)`: only a regular file is read (no FIFO, no
  device such as /dev/zero, no directory), checked with `os.stat` before it is opened and
  with `fstat` after (opened with O_NONBLOCK, so a FIFO swapped in meanwhile cannot block),
  and never more than `max_bytes`.
* `FINITE`: the pydantic model config that refuses NaN and ±inf for every float field
  (`ConfigDict(**FINITE, ...)`); the models of this package use it, and so can a backend's
  `Params` (the base class in vfd_hal/device.py: `model_config = ConfigDict(extra="forbid",
  frozen=True, **FINITE)`).
* `scalar_problem(model, raw)`: after pydantic accepted `raw` into `model`, the first leaf
  where it converted a scalar that a config file should have spelt exactly: a boolean from
  anything but `true`/`false` (`"yes"`, `1`), a number from a string (`"100"`) or from a
  boolean, and any number (also in free-form sections) that is not finite. Pydantic's own
  "strict" mode cannot do this for a YAML file: it would also refuse a list for a tuple.
* `FieldError(loc, message)`: what a model validator raises to name the key at fault;
  `check_bounds(model, bounds)` raises it for a field outside its [low, high].
* `SEED_MAX`: seeds are integers in [0, 2**32 - 1], the range every numpy generator (legacy
  `RandomState` included) and PyBullet accept.
"""

from __future__ import annotations

import math
import os
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel

FINITE: dict[str, Any] = {"allow_inf_nan": False}


class FieldError(ValueError):
    """Raised by a model validator to blame a key below the model (`loc`, e.g.
    ("safety", "watchdog_ms")) instead of the model as a whole."""

    def __init__(self, loc: tuple, message: str) -> None:
        super().__init__(message)
        self.loc = tuple(loc)


Bounds = dict[str, tuple[float, float]]


def check_bounds(model: BaseModel, bounds: Bounds, prefix: tuple = ()) -> None:
    """FieldError at the first field of `model` (or element of a list/tuple field) outside
    its inclusive [low, high] in `bounds`; None values are skipped. NaN is never inside."""
    for name, (low, high) in bounds.items():
        value = getattr(model, name, None)  # a table entry for a removed field: tests catch it
        items = list(enumerate(value)) if isinstance(value, (list, tuple)) else [(None, value)]
        for i, x in items:
            if x is not None and not low <= x <= high:
                loc = prefix + (name,) + (() if i is None else (i,))
                raise FieldError(loc, f"must be within [{low:g}, {high:g}], got {x:g}")
SEED_MAX = 2**32 - 1

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"))


def _kind(mode: int) -> str:
    for test, name in _KINDS:
        if test(mode):
            return name
    return "not a regular file"


def _stat_regular(path: str | Path) -> tuple[os.stat_result | None, str | None]:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None, "no such file"
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the path
        return None, f"cannot read: {getattr(exc, 'strerror', None) or exc}"
    if not stat.S_ISREG(st.st_mode):
        return None, f"is {_kind(st.st_mode)}, not a regular file"
    return st, None


def regular_file_problem(path: str | Path) -> str | None:
    """Why `path` cannot be read as a config or data file (None: it is a regular file)."""
    return _stat_regular(path)[1]


def read_regular_file(path: str | Path, max_bytes: int,
                      error: Callable[[str], Exception]) -> bytes:
    """The bytes of a regular file of at most `max_bytes`; else raise `error(message)`."""
    st, problem = _stat_regular(path)
    if st is None:
        raise error(problem or "cannot read")
    if st.st_size > max_bytes:
        raise error(f"is {st.st_size} bytes, more than the limit of {max_bytes} bytes")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | os.O_NOCTTY)
    except OSError as exc:
        raise error(f"cannot read: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):  # replaced between stat and open
            raise error(f"is {_kind(st.st_mode)}, not a regular file")
        chunks, size = [], 0
        while size <= max_bytes:  # files in /proc report size 0 but have content
            chunk = os.read(fd, max_bytes + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise error(f"cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if size > max_bytes:
        raise error(f"is more than the limit of {max_bytes} bytes")
    return b"".join(chunks)


# --------------------------------------------------------------------------- strict scalars


def _describe(raw: Any) -> str:
    if isinstance(raw, str):
        return f"the string {raw[:40]!r}" + ("…" if len(raw) > 40 else "")
    if isinstance(raw, bool):
        return f"the boolean {str(raw).lower()}"
    if isinstance(raw, (list, tuple)):
        return "a list"
    if isinstance(raw, dict):
        return "a mapping"
    return repr(raw)


def _leaf_problem(value: Any, raw: Any) -> str | None:
    if isinstance(raw, float) and not math.isfinite(raw):
        return f"must be a finite number, got {raw}"
    if isinstance(value, bool):
        if not isinstance(raw, bool):
            return f"must be true or false, got {_describe(raw)}"
    elif isinstance(value, (int, float)):
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            return f"must be a number, got {_describe(raw)}"
        if isinstance(value, float) and not math.isfinite(value):
            return f"must be a finite number, got {value}"
    return None


def nonfinite(raw: Any, loc: tuple = ()) -> tuple[tuple, float] | None:
    """(key path, value) of the first NaN or ±inf in plain data (dicts, lists, scalars)."""
    if isinstance(raw, float):
        return None if math.isfinite(raw) else (loc, raw)
    items = raw.items() if isinstance(raw, dict) else enumerate(raw) \
        if isinstance(raw, (list, tuple)) else ()
    for key, item in items:
        found = nonfinite(item, loc + (key,))
        if found:
            return found
    return None


def scalar_problem(value: Any, raw: Any, loc: tuple = ()) -> tuple[tuple, str] | None:
    """(key path, message) of the first scalar of `raw` that became `value` by a lax
    conversion, or that is not finite; None if there is none. Walks `value` (a validated
    model, or what a field holds) and `raw` (what the file said) side by side; where a
    validator reshaped the data so that the two no longer match, it stops looking."""
    if isinstance(value, BaseModel):
        if not isinstance(raw, dict):
            return None
        for name, field in type(value).model_fields.items():
            key = field.alias or name
            if key in raw:
                found = scalar_problem(getattr(value, name), raw[key], loc + (key,))
                if found:
                    return found
        return None
    if isinstance(value, dict) and isinstance(raw, dict):
        for key, item in raw.items():
            if key in value:
                found = scalar_problem(value[key], item, loc + (key,))
                if found:
                    return found
        return None
    if isinstance(value, (list, tuple)) and isinstance(raw, (list, tuple)):
        if len(value) != len(raw):
            return None
        for i, (v, r) in enumerate(zip(value, raw, strict=True)):
            found = scalar_problem(v, r, loc + (i,))
            if found:
                return found
        return None
    problem = _leaf_problem(value, raw)
    return (loc, problem) if problem else None
