"""YAML loading that remembers where each key came from, for errors with line numbers, and
that refuses, with `file:line: key: message` and never a traceback, whatever is not a sane
config file.

`load_yaml(path)` returns the plain data and a `Locator`; `Locator.line(("devices", "ft",
"params", "rate_hz"))` gives the line of the deepest key of that path present in the file.
`validate(model, data, locator, file, prefix)` runs pydantic and turns the first error into a
`ConfigError` that reads `file:line: key.path: message`; it then refuses the scalars that
pydantic converted laxly (`"yes"` for a boolean, `"100"` for a number) and any number that is
not finite (`vfd_hal.validation.scalar_problem`).

What a file may be (docs/config-limits.md):
- a regular file (not a FIFO, a device or a directory) of at most `MAX_BYTES`;
- UTF-8 (a UTF-8 byte-order mark at the very start is allowed, as YAML allows it);
- one YAML document, nested at most `MAX_DEPTH` deep, with at most `MAX_NODES` nodes once
  every alias is expanded (so an alias "bomb" stops before it is built), no alias of a node
  inside itself, and no key twice in one mapping (both lines are named).
Scalars follow the YAML 1.2 core schema, not PyYAML's YAML 1.1 default: only true/false are
booleans (`yes`, `no`, `on`, `off` are strings: no "Norway problem"), `1e-3` is a number
(1.1 reads it as a string), `017` is seventeen, and there are no implicit timestamps.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError
from yaml.constructor import ConstructorError, SafeConstructor
from yaml.resolver import BaseResolver

from vfd_hal.errors import ConfigError
from vfd_hal.validation import FieldError, nonfinite, read_regular_file, scalar_problem

M = TypeVar("M", bound=BaseModel)

MAX_BYTES = 1 << 20  # 1 MiB: the shipped configs are a few kB
MAX_DEPTH = 32       # the deepest shipped file nests 4 levels
MAX_NODES = 20_000   # scalars and collections, aliases expanded; the shipped files have < 300


# --------------------------------------------------------------------------- the loader


class _CoreResolver(BaseResolver):
    """The YAML 1.2 core schema's implicit tags, plus the merge key `<<`."""


_CORE = (
    ("tag:yaml.org,2002:bool", r"^(?:true|True|TRUE|false|False|FALSE)$", "tTfF"),
    ("tag:yaml.org,2002:null", r"^(?:~|null|Null|NULL|)$", ["~", "n", "N", ""]),
    ("tag:yaml.org,2002:int", r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$", "-+0123456789"),
    ("tag:yaml.org,2002:float", r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
     r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$", "-+.0123456789"),
    ("tag:yaml.org,2002:merge", r"^(?:<<)$", "<"),
)
_MERGE = "tag:yaml.org,2002:merge"
for _tag, _regexp, _first in _CORE:
    _CoreResolver.add_implicit_resolver(_tag, re.compile(_regexp), list(_first))


def _construct_int(loader: SafeConstructor, node: yaml.ScalarNode) -> int:
    text = loader.construct_scalar(node)
    try:
        if text.startswith(("0o", "0x")):
            return int(text[2:], 8 if text[1] == "o" else 16)
        return int(text, 10)
    except ValueError:  # more digits than Python converts (4300)
        raise ConstructorError(None, None, f"integer of {len(text)} characters is too long",
                               node.start_mark) from None


def _construct_float(loader: SafeConstructor, node: yaml.ScalarNode) -> float:
    text = loader.construct_scalar(node).lower()
    if text.endswith((".inf", ".nan")):
        return float(text.replace(".", ""))
    return float(text)


class _Constructor(SafeConstructor):
    pass


_Constructor.add_constructor("tag:yaml.org,2002:int", _construct_int)
_Constructor.add_constructor("tag:yaml.org,2002:float", _construct_float)

try:  # libyaml's parser: 5-10x faster; same events, same marks
    from yaml.cyaml import CParser as _Parser

    class _Loader(_Parser, _Constructor, _CoreResolver):
        def __init__(self, stream: str) -> None:
            _Parser.__init__(self, stream)
            _Constructor.__init__(self)
            _CoreResolver.__init__(self)
except ImportError:  # pragma: no cover - PyYAML built without libyaml
    from yaml.composer import Composer
    from yaml.parser import Parser
    from yaml.reader import Reader
    from yaml.scanner import Scanner

    class _Loader(Reader, Scanner, Parser, Composer, _Constructor, _CoreResolver):  # type: ignore
        def __init__(self, stream: str) -> None:
            Reader.__init__(self, stream)
            Scanner.__init__(self)
            Parser.__init__(self)
            Composer.__init__(self)
            _Constructor.__init__(self)
            _CoreResolver.__init__(self)


def _check_events(text: str) -> None:
    """Bound nesting and alias expansion on the event stream, before any node is built."""
    loader = _Loader(text)
    try:
        sizes: dict[str, int] = {}   # anchor -> nodes in its expanded subtree
        open_: list[tuple[str | None, int]] = []  # collections being read: (anchor, start)
        nodes = docs = 0
        while loader.check_event():
            ev = loader.get_event()
            line = ev.start_mark.line + 1
            if isinstance(ev, yaml.DocumentStartEvent):
                docs += 1
                if docs > 1:
                    raise ConfigError("more than one YAML document in one file", line=line)
            elif isinstance(ev, yaml.AliasEvent):
                if ev.anchor not in sizes:
                    if any(a == ev.anchor for a, _ in open_):
                        raise ConfigError(f"alias *{ev.anchor} refers to a node that "
                                          "contains it (a recursive structure)", line=line)
                    raise ConfigError(f"alias *{ev.anchor} names no anchor before it",
                                      line=line)
                nodes += sizes[ev.anchor]
            elif isinstance(ev, (yaml.ScalarEvent, yaml.CollectionStartEvent)):
                nodes += 1
                if isinstance(ev, yaml.ScalarEvent):
                    if ev.anchor is not None:
                        sizes[ev.anchor] = 1
                else:
                    open_.append((ev.anchor, nodes - 1))
                    if len(open_) > MAX_DEPTH:
                        raise ConfigError(f"nested more than {MAX_DEPTH} levels deep",
                                          line=line)
            elif isinstance(ev, yaml.CollectionEndEvent):
                anchor, start = open_.pop()
                if anchor is not None:
                    sizes[anchor] = nodes - start
            if nodes > MAX_NODES:
                raise ConfigError(f"more than {MAX_NODES} values (counting every alias "
                                  "expanded)", line=line)
    finally:
        loader.dispose()


# --------------------------------------------------------------------------- locating keys


class Locator:
    """Maps key paths (tuples of str/int) to 1-based line numbers in one YAML file."""

    def __init__(self, lines: dict[tuple, int] | None = None) -> None:
        self._lines = lines or {}

    def line(self, path: tuple) -> int | None:
        path = tuple(path)
        while path:
            if path in self._lines:
                return self._lines[path]
            path = path[:-1]
        return self._lines.get((), None)

    @classmethod
    def from_node(cls, node: yaml.Node | None) -> Locator:
        """Lines of every key path; a key twice in one mapping is a ConfigError."""
        lines: dict[tuple, int] = {}

        def walk(n: yaml.Node, path: tuple, merged: bool = False) -> None:
            # keys brought in by a merge key (`<<: *base`) yield to the mapping's own keys
            record = lines.setdefault if merged else lines.__setitem__
            lines.setdefault(path, n.start_mark.line + 1)
            if isinstance(n, yaml.MappingNode):
                seen: dict[tuple[str, str], int] = {}
                for k, v in n.value:
                    here = k.start_mark.line + 1
                    if not isinstance(k, yaml.ScalarNode):
                        raise ConfigError("a key must be a plain value, not a list or mapping",
                                          line=here, key=_dotted(path) or None)
                    key, ident = k.value, (k.tag, k.value)
                    if ident in seen:
                        raise ConfigError(f"duplicate key (first at line {seen[ident]}, again "
                                          f"at line {here})", line=here,
                                          key=_dotted(path + (key,)))
                    seen[ident] = here
                    if k.tag == _MERGE:
                        for m in v.value if isinstance(v, yaml.SequenceNode) else [v]:
                            if isinstance(m, yaml.MappingNode):
                                walk(m, path, merged=True)
                        continue
                    record(path + (key,), here)
                    walk(v, path + (key,), merged)
            elif isinstance(n, yaml.SequenceNode):
                for i, v in enumerate(n.value):
                    record(path + (i,), v.start_mark.line + 1)
                    walk(v, path + (i,), merged)

        if node is not None:
            walk(node, ())
        return cls(lines)


def _dotted(path: tuple) -> str:
    return ".".join(str(p) for p in path)


# --------------------------------------------------------------------------- loading


_FOREIGN_BOMS = ((b"\x00\x00\xfe\xff", "UTF-32"), (b"\xff\xfe\x00\x00", "UTF-32"),
                 (b"\xfe\xff", "UTF-16"), (b"\xff\xfe", "UTF-16"))


def _decode(raw: bytes) -> str:
    """UTF-8 text; ConfigError with the line of the first offending byte otherwise."""
    for bom, name in _FOREIGN_BOMS:
        if raw.startswith(bom):
            raise ConfigError(f"the file is {name} text (byte-order mark); save it as UTF-8",
                              line=1)
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 text (byte 0x{raw[exc.start]:02x})",
                          line=raw.count(b"\n", 0, exc.start) + 1) from None
    for ch, what in (("\0", "a NUL byte"), ("\ufeff", "a byte-order mark (U+FEFF)")):
        at = text.find(ch)
        if at >= 0:
            raise ConfigError(f"{what} inside the text", line=text.count("\n", 0, at) + 1)
    return text


def _parse(text: str) -> tuple[Any, Locator]:
    _check_events(text)
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        locator = Locator.from_node(node)  # before constructing: merge keys rewrite nodes
        data = loader.construct_document(node) if node is not None else None
    finally:
        loader.dispose()
    return data, locator


def load_yaml(path: str | Path) -> tuple[Any, Locator]:
    """Parse a YAML file; errors name the file and line."""
    path = Path(path)
    raw = read_regular_file(path, MAX_BYTES, lambda msg: ConfigError(msg, file=str(path)))
    try:
        return _parse(_decode(raw))
    except ConfigError as exc:
        raise ConfigError(exc.detail, file=str(path), line=exc.line, key=exc.key) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        problem = exc.problem or exc.context or "invalid YAML"
        raise ConfigError(f"invalid YAML: {problem}", file=str(path),
                          line=mark.line + 1 if mark is not None else None) from None
    except yaml.YAMLError as exc:  # ReaderError (a control character) has a position
        position = getattr(exc, "position", None)
        line = None
        if isinstance(position, int):
            line = _decode(raw)[:position].count("\n") + 1
        reason = getattr(exc, "reason", None) or str(exc)
        raise ConfigError(f"invalid YAML: {reason}", file=str(path), line=line) from None


# --------------------------------------------------------------------------- validating


def _message(err: dict) -> str:
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        return "unknown key"
    if err["type"] == "missing":
        return "required key is missing"
    for prefix in ("Value error, ", "Assertion failed, "):
        if msg.startswith(prefix):
            msg = msg[len(prefix):]
    return msg


def _data_path(data: Any, loc: tuple) -> tuple:
    """The part of a pydantic error location that names keys of the data: pydantic adds
    the member tried of a union (`int`, `literal['auto']`) which is no key of the file."""
    out, node = [], data
    for part in loc:
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list | tuple) and isinstance(part, int) and 0 <= part < len(node):
            node = node[part]
        elif isinstance(node, dict | list | tuple):
            if isinstance(node, dict) and isinstance(part, str) and not _is_union_tag(part):
                out.append(part)  # a missing required key: still the right path
            continue
        else:
            continue
        out.append(part)
    return tuple(out)


def _is_union_tag(part: str) -> bool:
    return ("[" in part and part.endswith("]")) or part in (
        "int", "float", "str", "bool", "list", "dict", "tuple", "none", "function-after")


def validate(model: type[M], data: Any, locator: Locator, file: str | Path | None,
             prefix: tuple = ()) -> M:
    """Validate `data` into `model`; on failure raise ConfigError with file, line and key."""
    data = data if data is not None else {}

    def error(message: str, loc: tuple) -> ConfigError:
        return ConfigError(message, file=str(file) if file else None,
                           line=locator.line(loc), key=_dotted(loc) or None)

    bad = nonfinite(data)
    if bad is not None:
        raise error(f"must be a finite number, got {bad[1]}", prefix + bad[0])
    try:
        result = model.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        more = exc.error_count() - 1
        suffix = f" (and {more} more error{'s' if more > 1 else ''})" if more else ""
        loc, message = prefix + _data_path(data, tuple(err["loc"])), _message(err)
        origin = err.get("ctx", {}).get("error")
        if isinstance(origin, FieldError):
            loc, message = loc + origin.loc, str(origin)
        raise error(message + suffix, loc) from None
    except (ValueError, TypeError, ArithmeticError) as exc:
        # raised outside pydantic's validators (e.g. by model_post_init): no key path
        raise error(str(exc), prefix) from None
    found = scalar_problem(result, data)
    if found is not None:
        loc, problem = found
        raise error(problem, prefix + loc)
    return result
