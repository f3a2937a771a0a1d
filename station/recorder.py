"""MCAP recording of every stream the station receives, openable in Foxglove.

One channel per stream topic (the Zenoh key), message encoding ``json`` (strict: a NaN or
infinity is written as ``null``), schema encoding
``jsonschema`` derived from the wire struct's fields (:func:`json_schema`). ``log_time`` is the
station's receive time, ``publish_time`` the publisher's ``stamp_ns``. Each estimator also gets a
``/<source>/pose`` channel in Foxglove's ``foxglove.PoseInFrame`` schema (frame ``L``, timestamp
= the estimate's camera-clock time) so that the 3D and plot panels show the trajectories as is;
ground truth likewise on ``/truth/pose``.

Liveliness changes are recorded on ``/nvbm/links`` (role, name, alive). The station's Foxglove view
(:mod:`station.foxglove`: transforms, scene, annotations, series) is written through
:meth:`McapRecorder.write_json`. With ``live`` (a :class:`station.foxglove.LiveServer`) every channel
is also a channel of the Foxglove WebSocket server and every message's JSON bytes, encoded once, go
to both; ``path=None`` is the live server alone (``nvbm station --no-record --foxglove ...``).

The file is written as ``NAME.partial`` and renamed to ``NAME`` by :meth:`McapRecorder.close` (a
clean end): a writer killed before that leaves the ``.partial``, whose complete chunks an MCAP
stream reader reads (:meth:`McapRecorder.flush` completes one; the station does once a second).
A ``.partial`` already there (an earlier writer that died) is moved aside, never overwritten.

The writer keeps one chunk index per chunk for the file's summary (~1.4 kB as Python objects; one a
second at the station's checkpoints, ~5 MB an hour): :class:`_SpilledChunkIndexes` keeps them in
an unlinked temporary file beside the recording instead, read back one at a time when the summary
is written -- the same bytes, memory that does not grow with the run.
"""

from __future__ import annotations

import io
import json
import tempfile
import types
import typing
from pathlib import Path
from typing import Any, Callable

import msgspec

from nvbm.messages.outdir import OutputError, check_parent_writable, partial_path
from nvbm.messages.wire import Message, to_builtins

from .foxglove import LIVE_STREAM_HZ

#: JSON bytes of a builtins tree: msgspec's encoder, several times cheaper a message than
#: ``json.dumps`` (the station writes ~1000 a second; ``bench/station.py``), and a NaN or infinity
#: becomes ``null``: JSON has no such numbers, and ``json.dumps`` writes a bare ``NaN``, which a
#: strict parser (Foxglove's ``JSON.parse``) refuses.
_json_encode = msgspec.json.Encoder().encode

_PRIMS = {int: {"type": "integer"}, float: {"type": "number"}, str: {"type": "string"},
          bool: {"type": "boolean"}, bytes: {"type": "string", "contentEncoding": "base64"}}

POSE_IN_FRAME_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {
            "position": {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}},
            "orientation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}},
        }},
    },
}
LINK_SCHEMA = {"title": "nvbm.LinkEvent", "type": "object",
               "properties": {"role": {"type": "string"}, "name": {"type": "string"}, "alive": {"type": "boolean"}}}


def _type_schema(tp: Any) -> dict:
    if tp in _PRIMS:
        return dict(_PRIMS[tp])
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        opts = [_type_schema(a) for a in args if a is not type(None)]
        s = opts[0] if len(opts) == 1 else {"anyOf": opts}
        return {"anyOf": [s, {"type": "null"}]} if type(None) in args else s
    if origin is list:
        return {"type": "array", "items": _type_schema(args[0]) if args else {}}
    if origin is tuple:
        return {"type": "array", "items": _type_schema(args[0]) if args else {}, "minItems": len(args),
                "maxItems": len(args)}
    if origin is dict:
        return {"type": "object", "additionalProperties": _type_schema(args[1]) if len(args) == 2 else {}}
    return {}


def json_schema(cls: type[Message]) -> dict:
    """The JSON schema of a wire struct as :func:`messages.wire.to_builtins` writes it."""
    props = {f.name: _type_schema(f.type) for f in msgspec.structs.fields(cls)}
    return {"title": cls.SCHEMA, "description": f"{cls.SCHEMA} version {cls.VERSION}", "type": "object",
            "properties": props}


def pose_in_frame(t_s: float, p, q_xyzw, frame_id: str = "L") -> dict:
    sec = int(t_s // 1)
    return {"timestamp": {"sec": sec, "nsec": int(round((t_s - sec) * 1e9)) % 1_000_000_000}, "frame_id": frame_id,
            "pose": {"position": dict(zip("xyz", map(float, p))), "orientation": dict(zip("xyzw", map(float, q_xyzw)))}}


class _SpilledChunkIndexes:
    """A stand-in for the ``list`` of ``ChunkIndex`` records that ``mcap.writer.Writer`` keeps for the
    summary: each appended one is serialised into an unlinked temporary file in ``folder``;
    iterating decodes them back in order (the writer only appends, and iterates once in ``finish``)."""

    def __init__(self, folder: Path):
        self._f = tempfile.TemporaryFile(dir=folder, prefix=".nvbm-mcap-index-")
        self._n = 0

    def append(self, index) -> None:
        from mcap.data_stream import RecordBuilder

        b = RecordBuilder()
        index.write(b)
        self._f.seek(0, io.SEEK_END)
        self._f.write(b.end())
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def __iter__(self):
        from mcap.data_stream import ReadDataStream
        from mcap.records import ChunkIndex

        self._f.flush()
        self._f.seek(0)
        stream = ReadDataStream(self._f)
        for _ in range(self._n):
            stream.read1()  # the opcode: CHUNK_INDEX
            body = stream.read(stream.read8())
            yield ChunkIndex.read(ReadDataStream(io.BytesIO(body)))

    def close(self) -> None:
        self._f.close()


class McapRecorder:
    """Write wire messages into an MCAP file (call :meth:`close`, or use ``with``); until then the
    file is ``path`` + ``.partial`` (:attr:`partial`). ``spill_indexes``: keep the chunk indexes on
    disk until the end (:class:`_SpilledChunkIndexes`; the file is the same either way)."""

    def __init__(self, path: str | Path | None, *, spill_indexes: bool = True, live=None):
        self._live = live
        self._live_ch: list = []  # per channel id: its live server channel (None: none)
        self._schemas: dict[str, int] = {}
        self._schema_bytes: dict[str, bytes] = {}
        self._channels: dict[str, int] = {}
        self._titles: dict[str, str] = {}
        self._seq: dict[int, int] = {}
        self._mcap_ch: list[int] = []  # per channel id: the MCAP writer's
        self.messages = 0
        self._w = self._f = None
        self.path = Path(path) if path is not None else None
        if path is None:
            return
        from mcap.writer import Writer

        check_parent_writable(self.path)
        if self.path.is_dir():
            raise OutputError(f"{self.path}: is a folder; expected an MCAP file path")
        self.partial = partial_path(self.path)
        try:
            self._f = open(self.partial, "wb")
        except OSError as exc:
            raise OutputError(f"{self.partial}: cannot be written ({exc.strerror})") from None
        self._w = Writer(self._f)
        self._indexes = None
        # the writer's own list of chunk indexes (a private name: left as it is by an mcap release without it)
        if spill_indexes and getattr(self._w, "_Writer__chunk_indices", None) == []:
            self._indexes = self._w._Writer__chunk_indices = _SpilledChunkIndexes(self.path.parent)
        self._w.start(profile="", library="nvbm")

    def _channel(self, topic: str, title: str, schema: dict | Callable[[], dict], live_hz: float | None = None) -> int:
        """The channel id of ``topic``, registered on first use with ``schema`` -- a dict, or a function
        returning it that is only called then (building a schema costs far more than a message:
        ``bench/station.py``); ``live_hz``: the live server's cap on the channel's rate."""
        ch = self._channels.get(topic)
        if ch is None:
            data = self._schema_bytes.get(title)
            if data is None:
                d = schema() if callable(schema) else schema
                data = self._schema_bytes[title] = json.dumps(d).encode()
            mcap_ch = -1
            if self._w is not None:
                sid = self._schemas.get(title)
                if sid is None:
                    sid = self._schemas[title] = self._w.register_schema(name=title, encoding="jsonschema", data=data)
                mcap_ch = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            ch = len(self._mcap_ch)
            self._mcap_ch.append(mcap_ch)
            self._live_ch.append(self._live.channel(topic, title, data, live_hz) if self._live is not None else None)
            self._channels[topic] = ch
            self._titles[topic] = title
        return ch

    def _add(self, ch: int, log_ns: int, publish_ns: int, obj: dict) -> None:
        k = self._seq.get(ch, 0) + 1
        self._seq[ch] = k
        data = _json_encode(obj)
        if self._w is not None:
            self._w.add_message(self._mcap_ch[ch], log_time=int(log_ns), data=data, publish_time=int(publish_ns),
                                sequence=k)
        live = self._live_ch[ch]
        if live is not None:
            self._live.log(live, data, log_ns)
        self.messages += 1

    def write_json(self, topic: str, title: str, schema: dict | Callable[[], dict], log_ns: int, obj: dict) -> None:
        """Record one JSON message ``obj`` of schema ``title`` on ``topic`` (``publish_time`` = ``log_ns``)."""
        self._add(self._channel(topic, title, schema), log_ns, log_ns, obj)

    def topics(self) -> dict[str, str]:
        """The channels registered so far: topic -> schema name."""
        return dict(self._titles)

    def write(self, topic: str, msg: Message, recv_ns: int) -> None:
        """Record one message received on ``topic`` (plus its Foxglove pose view when it has one)."""
        cls = type(msg)
        ch = self._channel(topic, cls.SCHEMA, lambda: json_schema(cls), LIVE_STREAM_HZ)
        stamp = getattr(msg, "stamp_ns", recv_ns)
        self._add(ch, recv_ns, stamp, to_builtins(msg))
        source = getattr(msg, "source", None)
        if source is not None and hasattr(msg, "p_LB"):
            pc = self._channel(f"/{source}/pose", "foxglove.PoseInFrame", lambda: POSE_IN_FRAME_SCHEMA, LIVE_STREAM_HZ)
            self._add(pc, recv_ns, stamp, pose_in_frame(msg.t_s, msg.p_LB, msg.q_xyzw))
        elif cls.SCHEMA == "nvbm.TruthBatch" and msg.t:
            pc = self._channel("/truth/pose", "foxglove.PoseInFrame", lambda: POSE_IN_FRAME_SCHEMA, LIVE_STREAM_HZ)
            self._add(pc, recv_ns, stamp, pose_in_frame(msg.t[-1], msg.p[-1], msg.q_xyzw[-1]))

    def link_event(self, role: str, name: str, alive: bool, recv_ns: int) -> None:
        ch = self._channel("/nvbm/links", LINK_SCHEMA["title"], lambda: LINK_SCHEMA)
        self._add(ch, recv_ns, recv_ns, {"role": role, "name": name, "alive": bool(alive)})

    def flush(self) -> None:
        """Complete the chunk in progress and hand the file's bytes to the OS: what was written so
        far survives the process being killed."""
        if self._f is None or self._f.closed:
            return
        flush = getattr(self._w, "flush", None)  # newer mcap releases; otherwise only the chunks already completed
        if flush is not None:
            flush()
        else:
            self._f.flush()

    def close(self) -> None:
        """Finish the file (summary, footer) and rename it from ``.partial`` to its name."""
        if self._f is None or self._f.closed:
            return
        self._w.finish()
        self._f.close()
        if self._indexes is not None:
            self._indexes.close()
        self.partial.replace(self.path)

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
