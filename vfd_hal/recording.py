"""Record a run as a ROS 2 bag (rosbag2, MCAP storage); read it back, also after a crash.

Writing: every message on `vfd/<cell>/**`, as it came off the wire (the payloads are
already CDR in ROS 2 layouts, see `vfd_hal.codec`; the project's own messages are
registered from their .msg texts, `codec.MSG_DEFINITIONS`). Topics are the keys with a
leading slash (`/vfd/cell1/ft/wrench`); log times are the messages' header stamps
(simulated or monotonic time of the run, ns). The bag opens in `ros2 bag`, Foxglove and
rosbags.

Crash safety: rosbags' `Writer` keeps the rosbag2 side (metadata.yaml, type hashes, QoS)
and the MCAP file is written by the reference `mcap` writer in small chunks (`CHUNK_BYTES`),
the pending chunk closed and flushed to the OS at least every `FLUSH_S` seconds. A process
killed with SIGKILL therefore leaves a file whose complete chunks are all readable by a
streaming reader; only the summary section and metadata.yaml (written on close) are
missing. `read_bag` reads such a bag up to its last complete chunk, `repair_bag` rewrites it
as a complete bag that every standard reader opens. The cell config, its scenario and its
calibration files are stored at the start of the file (an MCAP metadata record
`vfd.config`), so that `vfd replay` needs nothing but the bag.

Sources: the MCAP specification (https://mcap.dev/spec: records, chunks, summary, the
`ros2` profile), rosbag2's MCAP storage plugin (the `rosbag2` metadata record holding
`serialized_metadata`), rosbags' writer protocol (`rosbags.rosbag2.writer.StorageWriter`).
"""

from __future__ import annotations

import heapq
import itertools
import struct
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vfd_hal import codec
from vfd_hal.errors import InputError, VfdError

if TYPE_CHECKING:
    from vfd_hal.config import LoadedConfig

_TIME = struct.Struct("<iI")
SKIP_KEYS = ("/clock/", "/alive/")  # lockstep bookkeeping, not data
CHUNK_BYTES = 256 * 1024  # a crash loses at most the chunk being filled
FLUSH_S = 0.5  # ... and at most this much of the run's wall time
CONFIG_METADATA = "vfd.config"
REORDER_WINDOW_NS = 2_000_000_000  # read-ahead that puts messages back in stamp order


def typestore():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict = {}
    for name, text in codec.MSG_DEFINITIONS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def header_stamp_ns(payload: bytes) -> int | None:
    """The header stamp (ns) of a CDR payload whose message starts with a std_msgs/Header."""
    try:
        sec, nsec = _TIME.unpack_from(payload, 4)  # after the encapsulation header
    except struct.error:
        return None
    return sec * 1_000_000_000 + nsec


def cdr_sample(sample) -> tuple[str, bytes, int] | None:
    """(wire type name, CDR bytes, header stamp in ns) of a zenoh sample that carries one of
    the project's messages (encoding "application/cdr;<type>"), else None. The bytes are
    passed on as they are: recorder, live view and ROS 2 bridge never decode them."""
    type_name = str(sample.encoding).partition(";")[2]
    if type_name not in codec.MESSAGE_TYPES:
        return None
    data = sample.payload.to_bytes()
    stamp = header_stamp_ns(data)
    return None if stamp is None else (type_name, data, stamp)


# --------------------------------------------------------------------------- writing


class ChunkedMcapStorage:
    """rosbags' `StorageWriter` protocol on the `mcap` writer: small chunks, flushed often."""

    chunk_bytes = CHUNK_BYTES

    def __init__(self, path: Path, compression: Any) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = path / f"{path.name}.mcap"
        self._file = self.path.open("xb")
        self._mcap = Writer(self._file, chunk_size=self.chunk_bytes,
                            compression=CompressionType.NONE)
        self._mcap.start(profile="ros2", library="vfd-hal (mcap writer, rosbags metadata)")
        self._schemas: dict[str, int] = {}
        self._channels: dict[int, int] = {}  # rosbags connection id -> mcap channel id

    def add_msgtype(self, connection) -> None:
        fmt = "ros2msg" if connection.msgdef.format.name == "MSG" else "ros2idl"
        self._schemas[connection.msgtype] = self._mcap.register_schema(
            connection.msgtype, fmt, connection.msgdef.data.encode())

    def add_connection(self, connection, offered_qos_profiles: str) -> None:
        self._channels[connection.id] = self._mcap.register_channel(
            connection.topic, connection.ext.serialization_format,
            self._schemas[connection.msgtype], {"offered_qos_profiles": offered_qos_profiles})

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._mcap.add_metadata(name, data)
        self._file.flush()

    def write(self, connection, timestamp: int, data: bytes | memoryview) -> None:
        self._mcap.add_message(self._channels[connection.id], timestamp, bytes(data), timestamp)

    def flush(self) -> None:
        """Close the pending chunk and hand everything to the OS (no fsync)."""
        self._mcap.flush()

    def close(self, version: int, metadata: str) -> None:
        self._mcap.add_metadata("rosbag2", {"serialized_metadata": metadata})
        self._mcap.finish()
        self._file.close()

    def abort(self) -> None:
        self._file.close()


def _bag_writer(path: Path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    class _Writer(Writer):
        STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: ChunkedMcapStorage}

    return _Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)


def config_metadata(loaded: LoadedConfig) -> dict[str, str]:
    """The cell config, its scenario and calibration files as texts (for `vfd.config`)."""
    from vfd_hal.config import resolve

    data = {"config_path": str(loaded.path), "config.yaml": loaded.path.read_text()}
    if loaded.scenario_path is not None:
        data["scenario.yaml"] = loaded.scenario_path.read_text()
    for i, name in enumerate(loaded.model.calibration):
        data[f"calibration-{i}.yaml"] = resolve(loaded.base_dir, name).read_text()
    return data


class BagWriter:
    """A rosbag2 (MCAP) being written: connections by topic, a lock, periodic flushes."""

    def __init__(self, path: str | Path, flush_s: float = FLUSH_S) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise VfdError(f"recording: {self.path} exists already (a bag is a new folder)")
        self._store = typestore()
        self._writer = _bag_writer(self.path)
        self._writer.open()
        self._connections: dict[str, object] = {}
        self._lock = threading.Lock()
        self.count = 0
        self._closed = False
        self._stop = threading.Event()
        self._flusher = None
        if flush_s > 0:
            self._flusher = threading.Thread(target=self._flush_loop, args=(flush_s,),
                                             name="bag-flush", daemon=True)
            self._flusher.start()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        with self._lock:
            self._writer.storage.add_metadata(name, data)

    def write(self, topic: str, type_name: str, stamp_ns: int, data: bytes) -> None:
        with self._lock:
            if self._closed:
                return
            conn = self._connections.get(topic)
            if conn is None:
                conn = self._writer.add_connection(topic, type_name, typestore=self._store)
                self._connections[topic] = conn
            self._writer.write(conn, max(0, stamp_ns), data)
            self.count += 1

    def _flush_loop(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            with self._lock:
                if self._closed:
                    return
                self._writer.storage.flush()

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.close()


class BagRecorder:
    """Subscribes to every key of a cell on `session` and writes a rosbag2 (MCAP) at `path`.

    With `config`, the cell config and the files it names are stored in the bag first.
    """

    def __init__(self, session, cell: str, path: str | Path,
                 config: LoadedConfig | None = None) -> None:
        self.bag = BagWriter(path)
        self.path = self.bag.path
        if config is not None:
            self.bag.add_metadata(CONFIG_METADATA, config_metadata(config))
        self.skipped = 0
        self._sub = session.declare_subscriber(f"vfd/{cell}/**", self._on_sample)

    @property
    def count(self) -> int:
        return self.bag.count

    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        if any(s in key for s in SKIP_KEYS):
            return
        got = cdr_sample(sample)
        if got is None:
            self.skipped += 1
            return
        type_name, data, stamp = got
        self.bag.write("/" + key, type_name, stamp, data)

    def close(self, settle_s: float = 0.3) -> None:
        """Let in-flight messages land, then finish the bag."""
        deadline = time.monotonic() + 5.0
        last = -1
        while self.count != last and time.monotonic() < deadline:
            last = self.count
            time.sleep(settle_s)
        self._sub.undeclare()
        self.bag.close()


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True, slots=True)
class BagMessage:
    topic: str
    type_name: str
    stamp_ns: int
    data: bytes


@dataclass
class BagInfo:
    """What a pass over a bag found: topics, counts, and whether (and where) it was cut."""

    path: Path
    topics: dict[str, tuple[str, int]] = field(default_factory=dict)  # topic -> (type, n)
    messages: int = 0
    chunks: int = 0
    start_ns: int | None = None
    end_ns: int | None = None
    complete: bool = False  # the file ends with its footer (written on close)
    truncated: str | None = None  # why reading stopped early, if it did
    config: dict[str, str] | None = None  # the `vfd.config` metadata, if recorded

    def describe(self) -> str:
        span = ((self.end_ns - self.start_ns) * 1e-9
                if self.start_ns is not None and self.end_ns is not None else 0.0)
        state = "complete" if self.complete else (
            f"truncated ({self.truncated}): read up to its last complete chunk"
            if self.truncated else "no summary")
        return (f"{self.path}: {self.messages} messages on {len(self.topics)} topics in "
                f"{self.chunks} chunks, {span:.3f} s, {state}")


def mcap_file(path: str | Path) -> Path:
    """The .mcap file of a bag folder (or the file itself); InputError if there is none."""
    p = Path(path)
    if p.is_dir():
        files = sorted(p.glob("*.mcap"))
        if not files:
            raise InputError(f"{p}: no .mcap file in this folder (not an MCAP bag?)")
        if len(files) > 1:
            raise InputError(f"{p}: {len(files)} .mcap files; split bags are not supported")
        return files[0]
    if not p.is_file():
        raise InputError(f"{p}: no such bag (a folder with an .mcap file, or the file)")
    return p


def _records(path: Path, info: BagInfo) -> Iterator[BagMessage]:
    """Messages in file order; stops quietly at a cut, recording why in `info`."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    with path.open("rb") as fh:
        reader = StreamReader(fh, emit_chunks=True, record_size_limit=1 << 30)
        it = iter(reader.records)
        while True:
            try:
                rec = next(it)
                inner = breakup_chunk(rec, validate_crc=True) if isinstance(rec, Chunk) else [
                    rec]
            except StopIteration:
                return
            except (McapError, ValueError, struct.error, EOFError, MemoryError) as exc:
                info.truncated = f"{type(exc).__name__}: {exc}".rstrip(": ") or "cut"
                if info.truncated == "EndOfFile":
                    info.truncated = "the file ends inside a record"
                return
            if isinstance(rec, Chunk):
                info.chunks += 1
            for r in inner:
                if isinstance(r, Schema):
                    schemas[r.id] = r.name
                elif isinstance(r, Channel):
                    channels[r.id] = (r.topic, schemas.get(r.schema_id, ""))
                elif isinstance(r, Metadata) and r.name == CONFIG_METADATA:
                    info.config = dict(r.metadata)
                elif isinstance(r, Footer):
                    info.complete = True
                elif isinstance(r, Message):
                    ch = channels.get(r.channel_id)
                    if ch is None:
                        continue
                    yield BagMessage(ch[0], ch[1], r.log_time, r.data)


def read_bag(path: str | Path, info: BagInfo | None = None,
             window_ns: int = REORDER_WINDOW_NS) -> Iterator[BagMessage]:
    """Every message of a bag in stamp order (ties: file order), also of a truncated bag.

    Messages arrive in the file in the order they were received, which can differ from stamp
    order by a few milliseconds; a read-ahead of `window_ns` puts them back in order.
    Fills `info` (topics, counts, truncation) as it goes.
    """
    f = mcap_file(path)
    if info is None:
        info = BagInfo(f)
    info.path = f
    heap: list[tuple[int, int, BagMessage]] = []
    order = itertools.count()
    newest = None
    for m in _records(f, info):
        t, n = info.topics.get(m.topic, (m.type_name, 0))
        info.topics[m.topic] = (t, n + 1)
        info.messages += 1
        info.start_ns = m.stamp_ns if info.start_ns is None else min(info.start_ns, m.stamp_ns)
        info.end_ns = m.stamp_ns if info.end_ns is None else max(info.end_ns, m.stamp_ns)
        heapq.heappush(heap, (m.stamp_ns, next(order), m))
        newest = m.stamp_ns if newest is None else max(newest, m.stamp_ns)
        while heap and heap[0][0] < newest - window_ns:
            yield heapq.heappop(heap)[2]
    while heap:
        yield heapq.heappop(heap)[2]


def scan_bag(path: str | Path) -> BagInfo:
    """One pass over a bag: what it holds and whether it is complete."""
    info = BagInfo(Path(path))
    for _ in read_bag(path, info, window_ns=0):
        pass
    return info


def repair_bag(src: str | Path, dst: str | Path) -> BagInfo:
    """Rewrite a (truncated) bag as a complete one at `dst` (a new folder): every message
    of its complete chunks, with the summary and metadata.yaml that standard readers need."""
    info = BagInfo(Path(src))
    out = BagWriter(dst, flush_s=0)
    try:
        first = True
        for m in read_bag(src, info):
            if first and info.config is not None:
                out.add_metadata(CONFIG_METADATA, info.config)
            first = False
            out.write(m.topic, m.type_name, m.stamp_ns, m.data)
        if first and info.config is not None:
            out.add_metadata(CONFIG_METADATA, info.config)
    finally:
        out.close()
    return info


def restore_config(config: dict[str, str], where: Path | None = None) -> Path:
    """Write a bag's `vfd.config` back as files (config, scenario, calibrations) in a folder,
    the config pointing at the others; returns the config's path."""
    import yaml

    folder = Path(where) if where is not None else Path(tempfile.mkdtemp(prefix="vfd-bag-"))
    data = yaml.safe_load(config["config.yaml"])
    if not isinstance(data, dict):
        raise InputError("the bag's stored config is not a mapping")
    if "scenario.yaml" in config:
        (folder / "scenario.yaml").write_text(config["scenario.yaml"])
        data["scenario"] = "scenario.yaml"
    cals = sorted((k for k in config if k.startswith("calibration-")),
                  key=lambda k: int(k.split("-")[1].split(".")[0]))
    for k in cals:
        (folder / k).write_text(config[k])
    if cals or "calibration" in data:
        data["calibration"] = cals
    path = folder / "config.yaml"
    path.write_text(f"# restored from a bag; recorded from {config.get('config_path', '?')}\n"
                    + yaml.safe_dump(data, sort_keys=False))
    return path


# --------------------------------------------------------------------------- run outputs


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write JSON so that a reader (or a crash) never sees half a file: temp file, rename."""
    import json
    import os

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


class CsvStream:
    """A CSV file written row by row as the run goes (flushed by `flush()`), so that a run
    that dies keeps its rows up to the last flush."""

    def __init__(self, path: str | Path, columns: tuple[str, ...]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = self.path.open("w", buffering=1 << 16)
        self._f.write(",".join(columns) + "\n")
        self._f.flush()
        self._lock = threading.Lock()
        self.rows = 0
        self._closed = False

    def write(self, values) -> None:
        line = ",".join(f"{v:.9g}" for v in values) + "\n"
        with self._lock:
            if not self._closed:
                self._f.write(line)
                self.rows += 1

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self._f.flush()

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._f.close()


class Checkpoints:
    """Calls `actions` every `period_s` seconds (wall) on a thread of its own until `stop()`;
    an action that raises is logged once and kept (a checkpoint must not end a run)."""

    def __init__(self, actions, period_s: float = 1.0) -> None:
        import logging

        self._log = logging.getLogger(__name__)
        self.actions = list(actions)
        self._stop = threading.Event()
        self._failed: set[int] = set()
        self._thread = threading.Thread(target=self._loop, args=(period_s,),
                                        name="checkpoints", daemon=True)
        self._thread.start()

    def _loop(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            self.run_once()

    def run_once(self) -> None:
        for i, action in enumerate(self.actions):
            try:
                action()
            except Exception:
                if i not in self._failed:
                    self._failed.add(i)
                    self._log.exception("checkpoint %s failed; further failures not logged",
                                        getattr(action, "__name__", action))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
