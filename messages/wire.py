"""Wire types and the one codec every nvbm process speaks over Zenoh.

Every payload is a msgpack array ``[schema, version, body]``: ``schema`` names the message type
(``"nvbm.ImuBatch"`` ...), ``version`` its integer schema version, ``body`` the message struct
encoded as a msgpack array (msgspec ``array_like``: no field names on the wire). The header is
read first and the body is decoded with the decoder of that schema only once the version is
known, so an unknown schema, an unknown version and a malformed body are three distinct
:class:`WireError` messages -- a receiver counts and logs them and keeps running.

Numbers are columns (one list per field) so that a numpy structured array converts with
``.tolist()`` and back with one ``np.array`` per field; raw events (hundreds of thousands per
second, same host only) travel as the packed little-endian bytes of ``EVENT_DTYPE`` (13 B/event).

Measured on this machine (``bench/latency.py --codec``): an IMU sample 94 B, 1.6 us encode +
decode; tracks of 7 landmarks 266 B, 5 us; an estimate 236 B, 3.6 us; against ``json`` 2-3x
larger and 3-6x slower and ``pickle`` of the numpy rows 3-4x larger.

Ordering: Zenoh keeps the order of one key, not across keys (subscriber callbacks of different
keys run on different threads), so where the order of two streams matters it is in the data:
``ImuBatch.events_seq`` / ``EventPacket.imu_seq`` name the last message of the other stream
that precedes it (the front end replays them in the player's order), and tracks, IMU
and NVBMs carry their data times.

Times: ``stamp_ns`` is the publisher's wall clock (``time.time_ns()``) when the message was
made -- used only for latencies and link monitoring; ``t_s`` / ``t`` are the data clocks
(camera clock, except ``ImuBatch.t`` which is the IMU clock, as recorded).

The rover's own IMU (key ``<rover>/rover_imu``) travels as :class:`ImuBatch` too
(:func:`rover_imu_batch`): its ``t`` is the rover IMU's clock, its vectors are in the rover IMU's
frame R, and a receiver bounds it with :meth:`WireLimits.for_rover_imu` (1 s at the rover IMU's rate).

Validation (:func:`decode`): besides the types, a body is rejected as malformed when its parallel
lists disagree in length (2 times, 1 acceleration), a data time is NaN or infinite, an event
packet's times go backwards, a fixed-size field has the wrong size, an integer does not fit its
numpy field, or a batch is larger than the receiver's :class:`WireLimits` (a 140,000-sample IMU
batch once kept a back end busy for 45 minutes). Whether a time is plausible for its stream is
the node's question, not the codec's (``messages/streamclock.py``). A calibration message's JSON
body is validated field by field (``Calibration.from_dict``: schema, shapes, a rotation, a unit
gravity direction, sigmas >= 0), its version must match the header's, and its landmarks count as
rows.
"""

from __future__ import annotations

import json as _json
import math
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar

import msgspec
import numpy as np

from .errors import NvbmError
from .events import ESTIMATE_DTYPE, EVENT_DTYPE, IMU_DTYPE, NVBM_DTYPE, POSE_DTYPE, TRACK_DTYPE
from .rotations import R_from_quat_xyzw

__all__ = [
    "WireError", "Message", "EventPacket", "ImuBatch", "NvbmBatch", "TrackSet", "Estimate", "TruthBatch",
    "Status", "CalibrationMsg", "calibration_msg", "encode", "decode", "SCHEMAS", "imu_batch", "event_packet", "nvbm_batch", "track_set",
    "truth_batch", "estimate_from_row", "ESTIMATE_SOURCES", "WireLimits", "MAX_EVENTS", "rover_imu_batch",
    "ClockSync",
]

_EVENT_LE = EVENT_DTYPE.newbyteorder("<")

# integers that must fit the numpy field they go to (a larger one is a malformed body, not an OverflowError later)
Int32 = Annotated[int, msgspec.Meta(ge=-(2**31), le=2**31 - 1)]
Int64 = Annotated[int, msgspec.Meta(ge=-(2**63), le=2**63 - 1)]
UInt8 = Annotated[int, msgspec.Meta(ge=0, le=255)]

#: Events per :class:`EventPacket`: 2^18, room for 10 ms at 26 Mev/s (a packet is one IMU interval, 5 ms at 200 Hz).
MAX_EVENTS = 262_144


@dataclass(frozen=True)
class WireLimits:
    """The largest batches a receiver decodes; a larger one is rejected like a malformed payload.

    ``imu_samples``: samples per :class:`ImuBatch` (1 s of samples: :meth:`for_rig`); ``events``:
    events per :class:`EventPacket`; ``rows``: entries of every other list (landmarks of an NVBM
    window or a track set, poses of a truth batch, counters of a status).
    """

    imu_samples: int = 4001  # 1 s at 4 kHz: a receiver without a rig (the station)
    events: int = MAX_EVENTS
    rows: int = 4096

    def __post_init__(self) -> None:
        for name in ("imu_samples", "events", "rows"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"WireLimits.{name}: expected an integer >= 1, got {v!r}")

    @classmethod
    def for_rig(cls, rig, seconds: float = 1.0) -> "WireLimits":
        """Limits for a node of this rig: IMU batches of at most ``seconds`` at the rig's IMU rate."""
        return cls(imu_samples=math.ceil(rig.imu.rate_hz * seconds) + 1)

    @classmethod
    def for_rover_imu(cls, rig, seconds: float = 1.0) -> "WireLimits":
        """Limits for the rover IMU's key: batches of at most ``seconds`` at the rig's ``[rover_imu]``
        rate (the default limits when the rig has no such table)."""
        if rig.rover_imu is None:
            return cls()
        return cls(imu_samples=math.ceil(rig.rover_imu.rate_hz * seconds) + 1)


DEFAULT_LIMITS = WireLimits()


class WireError(NvbmError):
    """A payload could not be decoded: malformed (also: over the receiver's limits), unknown schema, or unknown version."""


class Message(msgspec.Struct, array_like=True, frozen=True):
    """Base of every wire type; ``SCHEMA`` and ``VERSION`` go in the payload header."""

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1


class EventPacket(Message, frozen=True):
    """A time-ordered packet of raw events (camera clock), same host only (never over a vehicle link)."""

    SCHEMA: ClassVar[str] = "nvbm.EventPacket"
    seq: Int64
    stamp_ns: Int64
    n: Annotated[int, msgspec.Meta(ge=0)]
    data: bytes  # n * 13 bytes, EVENT_DTYPE little-endian packed
    imu_seq: Int64 = 0  # seq of the last ImuBatch published before this packet (same-host ordering)

    def events(self) -> np.ndarray:
        """The ``EVENT_DTYPE`` array (a copy). On a little-endian host the wire's layout is
        ``EVENT_DTYPE``'s own: a copy of the bytes (numpy's record-by-record ``astype`` of the packed
        13-byte records costs several times more, per packet of a 20 Mev/s stream)."""
        if _EVENT_LE == EVENT_DTYPE:
            return np.frombuffer(self.data, dtype=np.uint8, count=self.n * EVENT_DTYPE.itemsize).copy().view(EVENT_DTYPE)
        return np.frombuffer(self.data, dtype=_EVENT_LE, count=self.n).astype(EVENT_DTYPE)


class ImuBatch(Message, frozen=True):
    """IMU samples, IMU clock: ``t`` (N,) s, ``accel`` (N, 3) m/s^2 and ``gyro`` (N, 3) rad/s in B."""

    SCHEMA: ClassVar[str] = "nvbm.ImuBatch"
    seq: Int64
    stamp_ns: Int64
    t: list[float]
    accel: list[tuple[float, float, float]]
    gyro: list[tuple[float, float, float]]
    events_seq: Int64 = 0  # seq of the last EventPacket published before these samples (same-host ordering)

    def samples(self) -> np.ndarray:
        """The ``IMU_DTYPE`` rows."""
        out = np.empty(len(self.t), IMU_DTYPE)
        out["t"] = self.t
        a = np.asarray(self.accel, dtype=np.float64).reshape(-1, 3)
        w = np.asarray(self.gyro, dtype=np.float64).reshape(-1, 3)
        for i, k in enumerate(("ax", "ay", "az")):
            out[k] = a[:, i]
        for i, k in enumerate(("gx", "gy", "gz")):
            out[k] = w[:, i]
        return out


class NvbmBatch(Message, frozen=True):
    """The NVBMs of one window (camera clock ``t_s`` = the window's end; raw sensor pixels)."""

    SCHEMA: ClassVar[str] = "nvbm.NvbmBatch"
    seq: Int64
    stamp_ns: Int64
    t_s: float
    window_s: float
    landmark_id: list[Int32]
    freq_hz: list[float]
    u_px: list[float]
    v_px: list[float]
    n_transitions: list[Int32]
    calibration_version: Int64 = 0  # the front end's calibration when the window closed (0: the rig file)

    def rows(self) -> np.ndarray:
        """The ``NVBM_DTYPE`` rows."""
        n = len(self.landmark_id)
        out = np.empty(n, NVBM_DTYPE)
        out["t"], out["window_s"] = self.t_s, self.window_s
        for k in ("landmark_id", "freq_hz", "u_px", "v_px", "n_transitions"):
            out[k] = getattr(self, k)
        return out


class TrackSet(Message, frozen=True):
    """Every live LTKF track at one IMU sample (camera clock ``t_s``; undistorted pixels); may be empty."""

    SCHEMA: ClassVar[str] = "nvbm.TrackSet"
    seq: Int64
    stamp_ns: Int64
    t_s: float
    landmark_id: list[Int32]
    u_px: list[float]
    v_px: list[float]
    var_px2: list[float]
    window_closed: bool = False  # True when an NVBM window closed at this sample (latency origin)
    calibration_version: Int64 = 0  # the calibration that undistorted these pixels (0: the rig file)

    def rows(self) -> np.ndarray:
        """The ``TRACK_DTYPE`` rows."""
        out = np.empty(len(self.landmark_id), TRACK_DTYPE)
        out["t"] = self.t_s
        for k in ("landmark_id", "u_px", "v_px", "var_px2"):
            out[k] = getattr(self, k)
        return out


ESTIMATE_SOURCES = ("tdkf", "smoother")


class Estimate(Message, frozen=True):
    """One state estimate of ``T_LB`` from ``source`` ("tdkf" or "smoother"), camera clock.

    ``cov_p_m2``: position covariance (3x3 row-major, m^2); ``cov_pose``: optional 6x6
    ``[dtheta_L, dp_L]`` (rad, m) row-major. ``compute_ms``: wall time the estimator spent on the
    input that produced it. ``origin_stamp_ns``: ``stamp_ns`` of the input message (tracks or
    NVBM) it answers, for end-to-end latency. ``gyro_bias_B`` (rad/s) and ``feedback`` (the
    estimate is good enough to feed the front end's LTKF) serve the UAV.
    """

    SCHEMA: ClassVar[str] = "nvbm.Estimate"
    seq: Int64
    stamp_ns: Int64
    source: str
    t_s: float
    p_LB: tuple[float, float, float]
    q_xyzw: tuple[float, float, float, float]
    v_L: tuple[float, float, float]
    cov_p_m2: list[float]
    status: UInt8
    n_landmarks: int
    compute_ms: float
    origin_stamp_ns: Int64
    feedback: bool = False
    gyro_bias_B: tuple[float, float, float] | None = None
    cov_pose: list[float] | None = None
    # the rover's angular rate in L (rad/s) at t_s, from its own IMU (or the constant-velocity model): the
    # front end's LTKF turns the UAV gyro into B's rate relative to L with it; None: a static rover
    rover_w_L: tuple[float, float, float] | None = None

    def R_LB(self) -> np.ndarray:
        """The rotation matrix (3, 3) of ``q_xyzw`` (normalised here; the closed form of
        :func:`nvbm.messages.rotations.R_from_quat_xyzw`, which the front end calls for every estimate
        it receives). Raises ``ValueError`` for a zero or non-finite quaternion."""
        try:
            return R_from_quat_xyzw(self.q_xyzw)
        except ValueError:
            raise ValueError(f"Estimate.q_xyzw: expected a finite non-zero quaternion, got {self.q_xyzw}") from None

    def row(self) -> np.ndarray:
        """The ``ESTIMATE_DTYPE`` row (1,)."""
        out = np.zeros(1, ESTIMATE_DTYPE)
        c = list(self.cov_p_m2) + [float("nan")] * 9
        out[0] = (self.t_s, *self.p_LB, *self.q_xyzw, *self.v_L, c[0], c[4], c[8], self.status,
                  min(max(self.n_landmarks, 0), 255))
        return out


class TruthBatch(Message, frozen=True):
    """Ground-truth poses ``T_LB`` (camera clock): ``t`` (N,), ``p`` (N, 3) m, ``q_xyzw`` (N, 4)."""

    SCHEMA: ClassVar[str] = "nvbm.TruthBatch"
    seq: Int64
    stamp_ns: Int64
    t: list[float]
    p: list[tuple[float, float, float]]
    q_xyzw: list[tuple[float, float, float, float]]

    def poses(self) -> np.ndarray:
        """The ``POSE_DTYPE`` rows."""
        out = np.empty(len(self.t), POSE_DTYPE)
        out["t"] = self.t
        p = np.asarray(self.p, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(self.q_xyzw, dtype=np.float64).reshape(-1, 4)
        for i, k in enumerate(("px", "py", "pz")):
            out[k] = p[:, i]
        for i, k in enumerate(("qx", "qy", "qz", "qw")):
            out[k] = q[:, i]
        return out


class Status(Message, frozen=True):
    """A node's heartbeat (1 Hz): its counters, state and the newest data time it handled.

    ``state``: "running", "done" (a player at the end of its recording) or "stopping".
    """

    SCHEMA: ClassVar[str] = "nvbm.Status"
    seq: Int64
    stamp_ns: Int64
    role: str
    name: str
    state: str
    t_s: float
    counters: dict[str, float]


class CalibrationMsg(Message, frozen=True):
    """The back end's current calibration (``nvbm/<rover>/calibration``, ~1 Hz and at each new version).

    ``data`` is the JSON form of :class:`~nvbm.messages.calibration.Calibration` (``to_dict``,
    schema ``nvbm.calibration/1``): a low-rate message of a few kB, where a readable, versioned
    body matters more than bytes. :func:`decode` validates it with ``Calibration.from_dict`` (a
    bad one is a malformed body, counted and dropped like any other); ``version`` repeats the
    calibration's version so that a receiver skips an old one without parsing it.
    """

    SCHEMA: ClassVar[str] = "nvbm.Calibration"
    seq: Int64
    stamp_ns: Int64
    version: Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
    data: str

    def calibration(self):
        """The :class:`~nvbm.messages.calibration.Calibration` (parsed and validated again)."""
        from .calibration import Calibration

        return Calibration.from_dict(_json.loads(self.data), where=f"{self.SCHEMA} data")


class ClockSync(Message, frozen=True):
    """One clock-sync exchange (:mod:`nvbm.messages.clocksync`): the back end's request
    (``<rover>/clock/ping``: ``t1_ns`` its clock, ``t2_ns = t3_ns = 0``) and the front end's answer
    (``<uav>/clock/pong``: ``t1_ns`` echoed, ``t2_ns``/``t3_ns`` its arrival and its answer, UAV clock)."""

    SCHEMA: ClassVar[str] = "nvbm.ClockSync"
    seq: Int64
    stamp_ns: Int64
    t1_ns: Int64
    t2_ns: Int64 = 0
    t3_ns: Int64 = 0


SCHEMAS: dict[str, type[Message]] = {
    c.SCHEMA: c for c in (EventPacket, ImuBatch, NvbmBatch, TrackSet, Estimate, TruthBatch, Status, CalibrationMsg,
                          ClockSync)
}

_encoder = msgspec.msgpack.Encoder()
_header = msgspec.msgpack.Decoder(tuple[str, int, msgspec.Raw])
_decoders = {name: msgspec.msgpack.Decoder(cls) for name, cls in SCHEMAS.items()}


def encode(msg: Message) -> bytes:
    """The payload ``[schema, version, body]`` of a wire message."""
    return _encoder.encode((msg.SCHEMA, msg.VERSION, msg))


def _max_body_bytes(cls: type[Message], limits: WireLimits) -> int:
    """An upper bound of a valid body's size (msgpack: at most 9 B a number), checked before decoding it:
    an oversized batch is refused without building its lists."""
    if cls is ImuBatch:
        return 256 + 70 * limits.imu_samples
    if cls is EventPacket:
        return 256 + EVENT_DTYPE.itemsize * limits.events + 8
    return 4096 + 256 * limits.rows


def _finite(name: str, v: float) -> None:
    if not math.isfinite(v):
        raise ValueError(f"{name} = {v}: expected a finite time")


def _lengths(limit: int, **lists) -> None:
    n = {k: len(v) for k, v in lists.items()}
    if len(set(n.values())) > 1:
        raise ValueError("parallel lists disagree in length (" + ", ".join(f"{k} {v}" for k, v in n.items())
                         + "): expected one entry per sample in each")
    first = next(iter(n))
    if n[first] > limit:
        raise ValueError(f"{n[first]} entries in {'/'.join(n)}: over the limit of {limit}")


def _validate(msg: Message, limits: WireLimits) -> None:
    """The checks msgspec's types cannot express (see the module docstring); raises ``ValueError``."""
    if isinstance(msg, ImuBatch):
        _lengths(limits.imu_samples, t=msg.t, accel=msg.accel, gyro=msg.gyro)
        if not all(map(math.isfinite, msg.t)):
            raise ValueError(f"t = {msg.t[:8]}...: expected finite times" if len(msg.t) > 8
                             else f"t = {msg.t}: expected finite times")
    elif isinstance(msg, EventPacket):
        if msg.n > limits.events:
            raise ValueError(f"n = {msg.n} events: over the limit of {limits.events} a packet")
        if len(msg.data) != msg.n * EVENT_DTYPE.itemsize:
            raise ValueError(f"{len(msg.data)} data bytes for n={msg.n} events, "
                             f"expected {msg.n * EVENT_DTYPE.itemsize}")
        if msg.n:
            t = np.frombuffer(msg.data, dtype=_EVENT_LE, count=msg.n)["t"].copy()  # (contiguous: 3x faster below)
            # one pass: ordered ends finite -> all finite (a NaN fails every comparison)
            if not (math.isfinite(t[0]) and math.isfinite(t[-1]) and (t[1:] >= t[:-1]).all()):
                if not np.isfinite(t).all():
                    raise ValueError("an event time is NaN or infinite: expected finite times")
                raise ValueError("event times go backwards: expected a time-ordered packet")
    elif isinstance(msg, NvbmBatch):
        _finite("t_s", msg.t_s)
        if not (math.isfinite(msg.window_s) and msg.window_s >= 0):
            raise ValueError(f"window_s = {msg.window_s}: expected a finite length >= 0")
        _lengths(limits.rows, landmark_id=msg.landmark_id, freq_hz=msg.freq_hz, u_px=msg.u_px, v_px=msg.v_px,
                 n_transitions=msg.n_transitions)
    elif isinstance(msg, TrackSet):
        _finite("t_s", msg.t_s)
        _lengths(limits.rows, landmark_id=msg.landmark_id, u_px=msg.u_px, v_px=msg.v_px, var_px2=msg.var_px2)
    elif isinstance(msg, Estimate):
        _finite("t_s", msg.t_s)
        if msg.source not in ESTIMATE_SOURCES:
            raise ValueError(f"source {msg.source!r}: expected one of {ESTIMATE_SOURCES}")
        if len(msg.cov_p_m2) != 9:
            raise ValueError(f"cov_p_m2 has {len(msg.cov_p_m2)} entries: expected 9 (3x3 row-major)")
        if msg.cov_pose is not None and len(msg.cov_pose) != 36:
            raise ValueError(f"cov_pose has {len(msg.cov_pose)} entries: expected 36 (6x6 row-major) or nil")
        if msg.rover_w_L is not None and not all(map(math.isfinite, msg.rover_w_L)):
            raise ValueError(f"rover_w_L = {msg.rover_w_L}: expected a finite rate (rad/s) or nil")
    elif isinstance(msg, TruthBatch):
        _lengths(limits.rows, t=msg.t, p=msg.p, q_xyzw=msg.q_xyzw)
        if not all(map(math.isfinite, msg.t)):
            raise ValueError("a time is NaN or infinite: expected finite times")
    elif isinstance(msg, Status):
        if len(msg.counters) > limits.rows:
            raise ValueError(f"{len(msg.counters)} counters: over the limit of {limits.rows}")
    elif isinstance(msg, CalibrationMsg):
        from .calibration import Calibration

        try:
            d = _json.loads(msg.data)
        except ValueError as exc:
            raise ValueError(f"data: not JSON ({exc}): expected the JSON form of a calibration") from None
        cal = Calibration.from_dict(d, where="data")  # an NvbmError names the field (caught by decode)
        if cal.version != msg.version:
            raise ValueError(f"version {msg.version} but data [version] {cal.version}: expected the same")
        if cal.landmark_ids.shape[0] > limits.rows:
            raise ValueError(f"{cal.landmark_ids.shape[0]} landmarks: over the limit of {limits.rows}")


def decode(payload: bytes | bytearray | memoryview, expect: type[Message] | None = None,
           limits: WireLimits = DEFAULT_LIMITS) -> Message:
    """Decode and validate a payload; ``expect`` restricts it to one type, ``limits`` bounds its batches.

    Raises:
        WireError: malformed header or body (also: parallel lists of different lengths, a
            non-finite time, a batch over ``limits``), unknown schema, unknown version,
            unexpected type.
    """
    try:
        schema, version, body = _header.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise WireError(f"malformed payload ({len(payload)} B): expected [schema, version, body] ({exc})") from None
    cls = SCHEMAS.get(schema)
    if cls is None:
        raise WireError(f"unknown schema {schema!r}: expected one of {sorted(SCHEMAS)}")
    if version != cls.VERSION:
        raise WireError(f"{schema}: unknown version {version}, this build reads version {cls.VERSION}")
    if expect is not None and cls is not expect:
        raise WireError(f"unexpected schema {schema!r}: expected {expect.SCHEMA!r}")
    size, cap = len(body), _max_body_bytes(cls, limits)
    if size > cap:
        raise WireError(f"{schema} v{version}: body of {size} B, over the limit of {cap} B "
                        f"({limits.imu_samples} IMU samples, {limits.events} events, {limits.rows} rows)")
    try:
        msg = _decoders[schema].decode(body)
        _validate(msg, limits)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise WireError(f"{schema} v{version}: malformed body ({exc})") from None
    except (ValueError, NvbmError) as exc:
        raise WireError(f"{schema} v{version}: {exc}") from None
    return msg


def to_builtins(msg: Message) -> dict[str, Any]:
    """A JSON-ready dict of a message (field names; event bytes summarised, not copied)."""
    d = msgspec.structs.asdict(msg)  # (the fields by name; 3x cheaper than a getattr loop)
    if isinstance(msg, EventPacket):
        ev = msg.events()
        d["data"] = None
        if ev.shape[0]:
            d.update(t_first=float(ev["t"][0]), t_last=float(ev["t"][-1]))
    return msgspec.to_builtins(d)


# ------------------------------------------------------------------------ numpy -> wire


def event_packet(events: np.ndarray, seq: int, stamp_ns: int, imu_seq: int = 0) -> EventPacket:
    """An :class:`EventPacket` of ``EVENT_DTYPE`` events."""
    return EventPacket(seq, stamp_ns, int(events.shape[0]), np.ascontiguousarray(events, dtype=_EVENT_LE).tobytes(),
                       int(imu_seq))


def imu_batch(imu: np.ndarray, seq: int, stamp_ns: int, events_seq: int = 0) -> ImuBatch:
    """An :class:`ImuBatch` of ``IMU_DTYPE`` rows."""
    a = np.stack([imu["ax"], imu["ay"], imu["az"]], axis=-1).tolist()
    w = np.stack([imu["gx"], imu["gy"], imu["gz"]], axis=-1).tolist()
    return ImuBatch(seq, stamp_ns, imu["t"].tolist(), [tuple(r) for r in a], [tuple(r) for r in w], int(events_seq))


def rover_imu_batch(imu: np.ndarray, seq: int, stamp_ns: int) -> ImuBatch:
    """An :class:`ImuBatch` of the rover's own IMU (``ROVER_IMU_DTYPE`` rows: rover IMU clock, frame R)."""
    return imu_batch(imu, seq, stamp_ns)


def nvbm_batch(rows: np.ndarray, seq: int, stamp_ns: int, calibration_version: int = 0) -> NvbmBatch:
    """An :class:`NvbmBatch` of ``NVBM_DTYPE`` rows of one window (same ``t``)."""
    return NvbmBatch(seq, stamp_ns, float(rows["t"][0]), float(rows["window_s"][0]), rows["landmark_id"].tolist(),
                     rows["freq_hz"].tolist(), rows["u_px"].tolist(), rows["v_px"].tolist(),
                     rows["n_transitions"].tolist(), int(calibration_version))


def track_set(rows: np.ndarray, t_s: float, seq: int, stamp_ns: int, window_closed: bool = False,
              calibration_version: int = 0) -> TrackSet:
    """A :class:`TrackSet` of ``TRACK_DTYPE`` rows at ``t_s`` (camera clock)."""
    return TrackSet(seq, stamp_ns, float(t_s), rows["landmark_id"].tolist(), rows["u_px"].tolist(),
                    rows["v_px"].tolist(), rows["var_px2"].tolist(), window_closed, int(calibration_version))


def calibration_msg(cal, seq: int, stamp_ns: int) -> CalibrationMsg:
    """A :class:`CalibrationMsg` of a :class:`~nvbm.messages.calibration.Calibration`."""
    return CalibrationMsg(seq, stamp_ns, int(cal.version), _json.dumps(cal.to_dict(), allow_nan=False))


def truth_batch(poses: np.ndarray, seq: int, stamp_ns: int) -> TruthBatch:
    """A :class:`TruthBatch` of ``POSE_DTYPE`` rows."""
    p = np.stack([poses["px"], poses["py"], poses["pz"]], axis=-1).tolist()
    q = np.stack([poses["qx"], poses["qy"], poses["qz"], poses["qw"]], axis=-1).tolist()
    return TruthBatch(seq, stamp_ns, poses["t"].tolist(), [tuple(r) for r in p], [tuple(r) for r in q])


def estimate_from_row(row: np.ndarray, source: str, seq: int, stamp_ns: int, *, compute_ms: float,
                      origin_stamp_ns: int, feedback: bool = False, gyro_bias_B: np.ndarray | None = None,
                      cov_pose: np.ndarray | None = None, cov_p_m2: np.ndarray | None = None,
                      rover_w_L: np.ndarray | None = None) -> Estimate:
    """An :class:`Estimate` from one ``ESTIMATE_DTYPE`` row (its variances fill a diagonal ``cov_p_m2``
    unless a full (3, 3) ``cov_p_m2`` is given)."""
    r = row.reshape(-1)[0]
    if cov_p_m2 is None:
        cov = [float(r["var_px"]), 0.0, 0.0, 0.0, float(r["var_py"]), 0.0, 0.0, 0.0, float(r["var_pz"])]
    else:
        cov = np.asarray(cov_p_m2, dtype=np.float64).reshape(9).tolist()
    return Estimate(
        seq, stamp_ns, source, float(r["t"]), (float(r["px"]), float(r["py"]), float(r["pz"])),
        (float(r["qx"]), float(r["qy"]), float(r["qz"]), float(r["qw"])),
        (float(r["vx"]), float(r["vy"]), float(r["vz"])), cov, int(r["status"]), int(r["n_landmarks"]),
        float(compute_ms), int(origin_stamp_ns), bool(feedback),
        None if gyro_bias_B is None else tuple(float(x) for x in np.asarray(gyro_bias_B).reshape(3)),
        None if cov_pose is None else np.asarray(cov_pose, dtype=np.float64).reshape(36).tolist(),
        None if rover_w_L is None else tuple(float(x) for x in np.asarray(rover_w_L).reshape(3)),
    )
