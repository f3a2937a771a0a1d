"""ROS 1 bags and ROS 2 bag folders (sqlite3 or mcap storage) through ``rosbags`` (no ROS install).

Events come from ``dvs_msgs/msg/EventArray`` (the rpg_dvs_ros / ESIM driver message), IMU from
``sensor_msgs/msg/Imu``. Topics are found by message type (the first, by name, when several
have it) or chosen with ``events_topic`` / ``imu_topic``. The rover's own IMU (also a
``sensor_msgs/msg/Imu``) is read only from the topic ``rover_imu_topic`` names (``--rover-imu-topic``;
never found by type: it would be mistaken for the UAV's), and needs the rig's ``[rover_imu]``. Clocks: each event's own ``ts``
(seconds + nanoseconds, the sensor clock the driver stamped), each IMU sample's
``header.stamp``; the bag's receive times are not used. Times are kept as they are in the bag
(often UNIX time: float64 seconds then resolve ~0.24 µs).

``dvs_msgs`` is not in rosbags' default typestores: its definitions (:data:`DVS_MSGS_ROS1`,
:data:`DVS_MSGS_ROS2`) are registered from their ``.msg`` text. Event arrays are decoded straight
from the serialized bytes with numpy (ROS 1 packs an ``Event`` in 13 bytes; CDR aligns it
to 14 then 16 bytes) -- rosbags' deserializer would build one Python object per event.
(Prophesee ``event_array_msgs`` carry vendor-encoded EVT3 bytes: not read here.)

Damage: rosbags needs a bag's index (ROS 1), an intact database (sqlite3) or the closing
summary (mcap). When it cannot open a ROS 1 bag (truncated, or never indexed after a crash) or
an mcap bag folder (truncated, or without ``metadata.yaml``), the file is read sequentially
instead -- ROS 1 records (``#ROSBAG V2.0``, then header / data records; chunks none, bz2 or lz4)
with rosbags' own record helpers, mcap through ``mcap``'s non-indexed ``StreamReader`` -- and the
complete chunks before the damage are used, with one ``UserWarning`` (at open) naming the file,
the messages, chunks, bag-time span and bytes recovered; the same decoders as the indexed path
read them. A truncated sqlite3 database is not salvaged: SQLite refuses a cut file as malformed
and its pages have no record structure to scan short of SQLite's own recovery, so it stays one
RecordingError, as does a bag with no complete chunk ("not a readable ... bag ...; is it
truncated? (no complete chunk either)"). If rosbags fails part way through the messages, the
stream ends there with a ``UserWarning`` and what was read is kept. A message that does not
decode as an EventArray is a RecordingError naming the topic and message index.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import RecordingError, where
from ..events import IMU_DTYPE
from ..rig import Rig
from .checks import EventChecker, check_batch_events, check_imu
from .common import make_event_batch, rebatch, resolve_rig

__all__ = ["RosbagRecording", "open_rosbag", "typestore", "EVENT_ARRAY", "IMU_MSG", "DVS_MSGS_ROS1", "DVS_MSGS_ROS2",
           "decode_event_array"]

EVENT_ARRAY = "dvs_msgs/msg/EventArray"
IMU_MSG = "sensor_msgs/msg/Imu"

#: ``dvs_msgs`` message definitions, ROS 1 spelling (``.msg`` text of rpg_dvs_ros).
DVS_MSGS_ROS1 = {
    "dvs_msgs/msg/Event": "uint16 x\nuint16 y\ntime ts\nbool polarity\n",
    EVENT_ARRAY: "Header header\nuint32 height\nuint32 width\nEvent[] events\n",
}
#: ``dvs_msgs`` message definitions, ROS 2 spelling (ros2 branch of rpg_dvs_ros).
DVS_MSGS_ROS2 = {
    "dvs_msgs/msg/Event": "uint16 x\nuint16 y\nbuiltin_interfaces/Time ts\nbool polarity\n",
    EVENT_ARRAY: "std_msgs/Header header\nuint32 height\nuint32 width\ndvs_msgs/Event[] events\n",
}

_EV_NAMES = ["x", "y", "sec", "nsec", "p"]


def _ev_dtype(order: str, offsets, itemsize: int, signed_sec: bool) -> np.dtype:
    sec = f"{order}i4" if signed_sec else f"{order}u4"
    return np.dtype({"names": _EV_NAMES, "formats": [f"{order}u2", f"{order}u2", sec, f"{order}u4", "u1"],
                     "offsets": list(offsets), "itemsize": itemsize})


_ROS1_EVENT = _ev_dtype("<", (0, 2, 4, 8, 12), 13, False)
_CDR_FIRST = {o: _ev_dtype(o, (0, 2, 4, 8, 12), 14, True) for o in "<>"}  # at a 4-aligned offset
_CDR_NEXT = {o: _ev_dtype(o, (0, 2, 6, 10, 14), 16, True) for o in "<>"}  # at offsets = 2 mod 4


def typestore(ros1: bool = False):
    """A rosbags typestore (Noetic or Humble) with ``dvs_msgs`` registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    defs = DVS_MSGS_ROS1 if ros1 else DVS_MSGS_ROS2
    types = {}
    for name, text in defs.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


class _Short(Exception):
    pass


def _u32(buf: memoryview, off: int, order: str) -> int:
    if off + 4 > len(buf):
        raise _Short
    return int.from_bytes(buf[off : off + 4], "little" if order == "<" else "big")


def decode_event_array(raw, cdr: bool) -> tuple[np.ndarray, int, int]:
    """Decode a serialized ``dvs_msgs/msg/EventArray`` without per-event Python objects.

    Args:
        raw: the message bytes (ROS 1 serialization, or CDR with its 4-byte encapsulation header).
        cdr: True for ROS 2 (CDR), False for ROS 1.

    Returns:
        (events with fields x, y, sec, nsec, p -- a view or small copy of ``raw`` --, width, height).

    Raises:
        ValueError: the bytes are shorter than the message they describe.
    """
    buf = memoryview(raw).cast("B")
    try:
        if not cdr:
            o = "<"
            str_len = _u32(buf, 12, o)
            pos = 16 + str_len
            height, width, n = (_u32(buf, pos + 4 * k, o) for k in range(3))
            start = pos + 12
            if start + 13 * n > len(buf):
                raise _Short
            ev = np.frombuffer(buf, dtype=_ROS1_EVENT, count=n, offset=start)
            return ev, width, height
        if len(buf) < 4:
            raise _Short
        o = "<" if buf[1] == 1 else ">"
        body = buf[4:]
        str_len = _u32(body, 8, o)
        pos = 12 + str_len
        pos += (-pos) % 4
        height, width, n = (_u32(body, pos + 4 * k, o) for k in range(3))
        start = pos + 12
        if n == 0:
            return np.empty(0, _CDR_NEXT[o]), width, height
        need = start + 14 + 16 * (n - 1) - 1  # the last element has no trailing padding
        if need > len(body):
            raise _Short
        first = np.frombuffer(body, dtype=_CDR_FIRST[o], count=1, offset=start)
        if n == 1:
            return first.astype(_CDR_NEXT[o]), width, height
        tail = bytes(body[start + 14 :]) + b"\0"  # pad the last element to its stride
        rest = np.frombuffer(tail, dtype=_CDR_NEXT[o], count=n - 1)
        ev = np.empty(n, _CDR_NEXT[o])
        ev[:1] = first.astype(_CDR_NEXT[o])
        ev[1:] = rest
        return ev, width, height
    except _Short:
        raise ValueError(f"{len(buf)} bytes are shorter than the EventArray they encode") from None


# ---------------------------------------------------------------------------------------------
# Damaged bags: the complete chunks, read in file order without the index / summary


@dataclass(frozen=True)
class _Conn:
    id: object
    topic: str
    msgtype: str


_Unit = tuple[list[_Conn], list[tuple[object, int, bytes]], int]  # (connections, (conn id, t ns, raw), bytes read)


def _ros1_units(path: Path) -> Iterator[_Unit]:
    """The records of a ROS 1 bag (v2.0) in file order, one unit per complete chunk (or top-level connection).

    Stops, without raising, at the first record that is cut short or does not parse: that is
    where the bag is truncated. Messages are stably sorted by bag time within each chunk (the
    order the index gives them).
    """
    from io import BytesIO

    from rosbags.rosbag1.reader import (Header, ReaderError, RecordType, decompressors, normalize, read_bytes,
                                        read_uint32)
    from rosbags.typesys.msg import normalize_msgtype

    def conn_of(header, data: bytes) -> _Conn:
        body = Header.read(BytesIO(len(data).to_bytes(4, "little") + data))
        return _Conn(header.get_uint32("conn"), normalize(header.get_string("topic")),
                     normalize_msgtype(body.get_string("type")))

    with path.open("rb") as f:
        if f.readline() != b"#ROSBAG V2.0\n":
            return
        while True:
            try:
                header = Header.read(f)
                op = header.get_uint8("op")
                data = read_bytes(f, read_uint32(f))
                if op == RecordType.CONNECTION:
                    yield [conn_of(header, data)], [], f.tell()
                    continue
                if op != RecordType.CHUNK:
                    continue  # bag header, index data, chunk info: the index, not needed here
                raw = decompressors[header.get_string("compression")](data)
                src, conns, msgs = BytesIO(raw), [], []
                while src.tell() < len(raw):
                    rh = Header.read(src)
                    rdata = read_bytes(src, read_uint32(src))
                    rop = rh.get_uint8("op")
                    if rop == RecordType.CONNECTION:
                        conns.append(conn_of(rh, rdata))
                    elif rop == RecordType.MSGDATA:
                        msgs.append((rh.get_uint32("conn"), rh.get_time("time"), rdata))
            except (ReaderError, KeyError, ValueError, OSError, EOFError, RuntimeError):
                return  # cut short, an unknown compression or undecompressable data: the damaged tail
            msgs.sort(key=lambda m: m[1])
            yield conns, msgs, f.tell()


def _mcap_units(files: list[Path]) -> Iterator[_Unit]:
    """The records of ROS 2 ``.mcap`` files in file order, one unit per complete chunk, through
    ``mcap``'s non-indexed ``StreamReader``; stops at the first damaged record (the truncation)."""
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk
    from rosbags.typesys.msg import normalize_msgtype

    done = 0
    for k, file in enumerate(files):
        with file.open("rb") as f:
            schemas: dict[int, str] = {}
            records = StreamReader(f, emit_chunks=True).records
            while True:
                try:
                    rec = next(records)
                    recs = breakup_chunk(rec) if isinstance(rec, Chunk) else [rec]
                except StopIteration:
                    break
                except Exception:  # mcap raises several types (EndOfFile, struct.error, ...) on a cut record
                    return
                conns, msgs = [], []
                for r in recs:
                    if isinstance(r, Schema):
                        schemas[r.id] = normalize_msgtype(r.name)
                    elif isinstance(r, Channel):
                        conns.append(_Conn((k, r.id), r.topic, schemas.get(r.schema_id, "")))
                    elif isinstance(r, Message):
                        msgs.append(((k, r.channel_id), r.log_time, r.data))
                msgs.sort(key=lambda m: m[1])
                yield conns, msgs, done + f.tell()
            done += f.tell()


class _Scanned:
    """The complete part of a truncated bag, read sequentially: the subset of rosbags' ``AnyReader``
    used here (``connections``, ``messages``, ``deserialize``, ``is2``, ``start_time``, ``end_time``).

    Opening reads the whole file once (a chunk at a time) for its connections and extent; each
    ``messages`` call reads it again. Messages come chunk by chunk in file order, sorted by bag time
    within a chunk; chunks that overlap in time (which recorders do not write) stay in file order,
    and the event checks then report any event time that goes back.
    """

    def __init__(self, path: Path, is2: bool):
        self.path, self.is2 = path, is2
        self._files = sorted(path.glob("*.mcap")) if is2 else [path]
        self.size = sum(f.stat().st_size for f in self._files)
        conns: dict[object, _Conn] = {}
        self.n_messages, self.n_units, self.bytes_read = 0, 0, 0
        self.start_time, self.end_time = 2**63 - 1, 0
        for cs, msgs, upto in self._units():
            conns.update((c.id, c) for c in cs)
            self.n_messages += len(msgs)
            self.n_units += bool(msgs)
            self.bytes_read = upto
            if msgs:
                self.start_time = min(self.start_time, msgs[0][1])
                self.end_time = max(self.end_time, msgs[-1][1] + 1)  # exclusive, as rosbags
        self.connections = list(conns.values())
        self._store = None

    def _units(self) -> Iterator[_Unit]:
        return _mcap_units(self._files) if self.is2 else _ros1_units(self.path)

    def messages(self, connections=(), start: int | None = None, stop: int | None = None):
        """(connection, bag time ns, raw bytes) of the complete chunks, in the order above."""
        want = {c.id: c for c in (connections or self.connections)}
        for _, msgs, _ in self._units():
            for cid, t, raw in msgs:
                if cid in want and (start is None or t >= start) and (stop is None or t < stop):
                    yield want[cid], t, raw

    def deserialize(self, raw: bytes, msgtype: str):
        if self._store is None:
            self._store = typestore(ros1=not self.is2)
        if self.is2:
            return self._store.deserialize_cdr(raw, msgtype)
        return self._store.deserialize_ros1(raw, msgtype)

    def close(self) -> None:
        pass


@contextmanager
def _anyreader(path: Path, warn: bool = False):
    """An open rosbags ``AnyReader`` or, when that fails, the bag's complete part read sequentially
    (:class:`_Scanned`, a ``UserWarning`` when ``warn``); nothing readable is a RecordingError."""
    from rosbags.highlevel import AnyReader

    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except Exception as exc:  # rosbags raises several unrelated types (ReaderError, AnyReaderError, ...)
        kind = "ROS 2 bag folder" if path.is_dir() else "ROS 1 bag"
        why = f"{path}: not a readable {kind} ({type(exc).__name__}: {exc})"
        reader = _salvage(path, why, warn)
    try:
        yield reader
    finally:
        reader.close()


def _salvage(path: Path, why: str, warn: bool) -> _Scanned:
    # sqlite3 storage is not salvaged: a cut database has no readable record structure
    # short of SQLite's own recovery, and sqlite3 refuses it as "malformed".
    is2 = path.is_dir()
    scanned = _Scanned(path, is2) if (not is2 or any(path.glob("*.mcap"))) else None
    if scanned is None or scanned.n_messages == 0:
        raise RecordingError(f"{why}; is it truncated? (no complete chunk either)") from None
    if warn:
        span = (scanned.end_time - 1 - scanned.start_time) / 1e9
        warnings.warn(f"{why}; is it truncated? Reading its complete part sequentially: {scanned.n_messages} "
                      f"messages in {scanned.n_units} chunks, {span:.3f} s of bag time, {scanned.bytes_read} of the "
                      f"file's {scanned.size} bytes ({100 * scanned.bytes_read / max(scanned.size, 1):.0f} %)",
                      stacklevel=4)
    return scanned


def _topics_of(reader, msgtype: str) -> list[str]:
    return sorted({c.topic for c in reader.connections if c.msgtype == msgtype})


def _choose(reader, path: Path, given: str | None, msgtype: str, what: str, required: bool) -> str | None:
    topics = {c.topic: c.msgtype for c in reader.connections}
    listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
    if given is not None:
        if given not in topics:
            raise RecordingError(f"{path}: no topic {given!r}; topics are {listing}")
        if topics[given] != msgtype:
            raise RecordingError(f"{path}: topic {given!r} is {topics[given]}; expected {msgtype} for the {what}")
        return given
    found = _topics_of(reader, msgtype)
    if not found:
        if required:
            raise RecordingError(f"{path}: no {msgtype} topic for the {what}; topics are {listing}")
        return None
    return found[0]


def _messages(reader, path: Path, topic: str, start=None, stop=None) -> Iterator[tuple[int, bytes]]:
    conns = [c for c in reader.connections if c.topic == topic]
    it = reader.messages(connections=conns, start=start, stop=stop)
    i = 0
    while True:
        try:
            _, stamp, raw = next(it)
        except StopIteration:
            return
        except Exception as exc:  # a damaged tail: keep what was complete
            warnings.warn(f"{path} [{topic}]: unreadable after message {i} ({type(exc).__name__}: {exc}); "
                          f"using the {i} complete messages before it (is the bag truncated?)", stacklevel=3)
            return
        i += 1
        yield stamp, raw


@dataclass
class RosbagRecording:
    """An opened ROS 1 or ROS 2 bag (``Recording`` interface); the bag is reopened for each read."""

    path: Path
    rig: Rig
    events_topic: str
    imu_topic: str | None
    is_ros2: bool
    _imu: np.ndarray | None = field(default=None, repr=False)
    rover_imu_topic: str | None = None

    def events(self, batch_events: int = 1_000_000) -> Iterator[np.ndarray]:
        """Stream ``EVENT_DTYPE`` batches of exactly ``batch_events`` (the last fewer), validated."""
        batch_events = check_batch_events(batch_events)
        return rebatch(self._pieces(), batch_events)

    def _decode(self, raw, i: int) -> np.ndarray:
        try:
            ev, width, height = decode_event_array(raw, cdr=self.is_ros2)
        except ValueError as exc:
            raise RecordingError(f"{where(self.path, key=f'{self.events_topic} message {i}')}: {exc}; "
                                 f"expected a complete {EVENT_ARRAY}") from None
        cam = self.rig.camera
        if (width, height) != (0, 0) and (width, height) != (cam.width, cam.height):
            raise RecordingError(
                f"{where(self.path, key=f'{self.events_topic} message {i}')}: events of a {width}x{height} "
                f"sensor but the rig's camera is {cam.width}x{cam.height}; expected the rig of this sensor"
            )
        return ev

    def _pieces(self, start=None, stop=None) -> Iterator[np.ndarray]:
        check = EventChecker(self.path, self.rig, stream=f"{self.events_topic} event")
        with _anyreader(self.path) as reader:
            for i, (_, raw) in enumerate(_messages(reader, self.path, self.events_topic, start, stop)):
                ev = self._decode(raw, i)
                t = ev["sec"].astype(np.float64) + ev["nsec"].astype(np.float64) / 1e9
                check(t, ev["x"], ev["y"], ev["p"])
                yield make_event_batch(t, ev["x"], ev["y"], ev["p"])

    def imu(self) -> np.ndarray:
        """All ``sensor_msgs/Imu`` samples (``IMU_DTYPE``, header stamps); empty without an IMU topic."""
        if self.imu_topic is None:
            return np.empty(0, IMU_DTYPE)
        if self._imu is None:
            self._imu = self._read_imu_topic(self.imu_topic)
        return self._imu.copy()

    def rover_imu(self) -> np.ndarray | None:
        """The rover's own IMU from ``rover_imu_topic`` (``ROVER_IMU_DTYPE``, header stamps), or None."""
        return None if self.rover_imu_topic is None else self._read_imu_topic(self.rover_imu_topic)

    def _read_imu_topic(self, topic: str) -> np.ndarray:
        rows = []
        with _anyreader(self.path) as reader:
            for i, (_, raw) in enumerate(_messages(reader, self.path, topic)):
                try:
                    m = reader.deserialize(raw, IMU_MSG)
                except Exception as exc:
                    raise RecordingError(f"{where(self.path, key=f'{topic} message {i}')}: cannot "
                                         f"decode ({exc}); expected a {IMU_MSG}") from None
                a, w, st = m.linear_acceleration, m.angular_velocity, m.header.stamp
                rows.append((st.sec + st.nanosec / 1e9, a.x, a.y, a.z, w.x, w.y, w.z))
        imu = np.array(rows, dtype=np.float64).reshape(-1, 7)
        out = np.empty(imu.shape[0], IMU_DTYPE)
        for j, k in enumerate(IMU_DTYPE.names):
            out[k] = imu[:, j]
        return check_imu(out, self.path, f"{topic} message")

    def groundtruth(self) -> None:
        """Ground truth is not read from bags: None."""
        return None

    def duration_s(self) -> tuple[float, float]:
        """(first, last) event time, seconds: the first message, and the messages of the bag's last second."""
        with closing(self._pieces()) as pieces:
            first = next((b for b in pieces if b.shape[0]), None)
        if first is None:
            raise RecordingError(f"{self.path} [{self.events_topic}]: no events")
        with _anyreader(self.path) as reader:
            end = reader.end_time
            span = reader.end_time - reader.start_time
        back = 1_000_000_000
        while True:
            last = math.nan
            with closing(self._tail(end - back)) as tail:
                for i, (_, raw) in enumerate(tail):
                    ev = self._decode(raw, i)
                    if ev.shape[0]:
                        last = float(ev["sec"][-1]) + float(ev["nsec"][-1]) / 1e9
            if not math.isnan(last) or back > span:
                return float(first["t"][0]), float(first["t"][-1]) if math.isnan(last) else last
            back *= 8

    def _tail(self, start_ns: int) -> Iterator[tuple[int, bytes]]:
        with _anyreader(self.path) as reader:
            yield from _messages(reader, self.path, self.events_topic, start=max(start_ns, 0))


def open_rosbag(path: str | Path, rig: Rig | str | Path | None = None, *, events_topic: str | None = None,
                imu_topic: str | None = None, rover_imu_topic: str | None = None) -> RosbagRecording:
    """Open a ROS 1 ``.bag`` or a ROS 2 bag folder.

    ``rover_imu_topic``: the rover's own ``sensor_msgs/Imu`` topic (None: no rover IMU). The UAV's
    IMU, when found by type, is then the first other IMU topic.

    Raises:
        RecordingError: unreadable bag, no EventArray topic (or ``events_topic`` missing / of
            another type), ``imu_topic`` or ``rover_imu_topic`` missing or of another type, the
            same topic given for both IMUs, a rover IMU with a rig without ``[rover_imu]``, no rig.
    """
    path = Path(path)
    with _anyreader(path, warn=True) as reader:
        ev_topic = _choose(reader, path, events_topic, EVENT_ARRAY, "events", required=True)
        rover = _choose(reader, path, rover_imu_topic, IMU_MSG, "rover IMU", required=False) \
            if rover_imu_topic is not None else None
        if rover is not None and imu_topic is None:
            imu = next((t for t in _topics_of(reader, IMU_MSG) if t != rover), None)
        else:
            imu = _choose(reader, path, imu_topic, IMU_MSG, "IMU", required=False)
        is2 = bool(reader.is2)
    if rover is not None and rover == imu:
        raise RecordingError(f"{path}: topic {rover!r} given for both the UAV's IMU and the rover's; "
                             "expected two different sensor_msgs/Imu topics")
    rig = resolve_rig(path, rig, "bag")
    if rover is not None and rig.rover_imu is None:
        raise RecordingError(f"{path} [{rover}]: a rover IMU topic but the rig ({rig.source}) has no [rover_imu] "
                             "table; expected its mount R_LR/t_LR, clock offset and noise there")
    return RosbagRecording(path, rig, ev_topic, imu, is2, rover_imu_topic=rover)
