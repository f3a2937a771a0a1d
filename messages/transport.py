"""Zenoh sessions for the nvbm nodes: config from JSON5, typed publishers, counted decoding.

The only module besides ``*/node.py`` that imports zenoh (lazily: importing this module does not
load zenoh until a config is built). The rules it follows (DESIGN.md): a Python session in
``router`` mode is the hub (the rover); TCP links; a 2 s lease so that a dead link is noticed
within seconds; every session is closed (``with open_session(...)``) or the interpreter can hang
at exit; never ``fork`` after opening one.

:class:`NodeIO` is what a node holds: its liveliness token, a heartbeat publisher, encoding
publishers, and subscribers that decode payloads into an inbox queue or hand them to a callback
(run in a Python thread of its own per subscriber: Zenoh's default, indirect callbacks) -- a
payload that fails to decode (malformed, unknown schema or version, over the subscriber's
:class:`~nvbm.messages.wire.WireLimits`) is counted per stream and logged (rate-limited), never
raised into the node. Publishers are express (no batching) with a Zenoh priority per
stream (:data:`PRIORITIES`); :class:`HopLog` keeps the wall-clock stamps of a message's path for
the per-hop latency figures (``bench/latency.py``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from .errors import NvbmError
from .keys import LINK_PUTS, LINK_SUBS, LOCAL_PUTS, LOCAL_SUBS, Keys, link_key
from .ratelimit import RateLimitedLog
from .wire import DEFAULT_LIMITS, Message, Status, WireError, WireLimits, decode, encode

log = logging.getLogger(__name__)

DEFAULT_LEASE_MS = 2000
#: How long a DROP publisher waits for room in a full link queue before dropping (us; zenoh's
#: default is 1 ms): long enough that a lossy TCP link keeps its IMU samples, short enough that an
#: outage never stalls a node for long (tests/distributed/test_netns_faults.py).
DROP_WAIT_US = 50_000
#: Zenoh's priorities, highest first (``Publisher`` ``priority=``). The nodes use
#: ``interactive_high`` for the filter's path (imu, tracks, estimate/tdkf), ``data_high`` for the
#: smoother's (nvbm, estimate/smoother), ``data_low`` for ground truth and heartbeats.
PRIORITIES = ("real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low", "background")


class TransportError(NvbmError):
    """A Zenoh config could not be read or a session could not be opened."""


@dataclass(frozen=True)
class SessionOptions:
    """Overrides applied on top of a JSON5 config file (``None`` keeps the file's value).

    ``mode``: "router" | "peer" | "client"; ``listen``/``connect``: endpoints such as
    ``tcp/127.0.0.1:7447``; ``shared_memory``: False to behave like separate hosts;
    ``multicast_scouting``: False (default) so that nodes only meet through configured endpoints.
    """

    mode: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    shared_memory: bool | None = None
    multicast_scouting: bool | None = False
    lease_ms: int | None = None


def make_config(path: str | Path | None = None, options: SessionOptions = SessionOptions()):
    """A ``zenoh.Config`` from a JSON5 file (or the defaults) with ``options`` applied.

    The defaults (no file): 2 s lease; opening waits up to 30 s for the ``connect`` endpoints
    (then raises), and a lost connection is retried every 0.25-1 s, so a restarted hub is found again.
    """
    import zenoh

    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise TransportError(f"{p}: zenoh config not found (expected a JSON5 file, see deploy/)")
        try:
            cfg = zenoh.Config.from_file(str(p))
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise TransportError(f"{p}: invalid zenoh JSON5 config ({exc})") from None
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("transport/link/tx/lease", str(DEFAULT_LEASE_MS))
        # wait up to 30 s for the connect endpoints at start (then fail clearly); once connected,
        # keep retrying a lost one (a restarted hub is found again)
        cfg.insert_json5("connect/exit_on_failure", "true")
        cfg.insert_json5("connect/timeout_ms", "30000")
        cfg.insert_json5("connect/retry", "{period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2}")
    o = options
    try:
        if o.mode is not None:
            if o.mode not in ("router", "peer", "client"):
                raise TransportError(f"zenoh mode {o.mode!r}: expected router, peer or client")
            cfg.insert_json5("mode", json.dumps(o.mode))
        if o.listen is not None:
            cfg.insert_json5("listen/endpoints", json.dumps(list(o.listen)))
        if o.connect is not None:
            cfg.insert_json5("connect/endpoints", json.dumps(list(o.connect)))
        if o.shared_memory is not None:
            cfg.insert_json5("transport/shared_memory/enabled", json.dumps(o.shared_memory))
        if o.multicast_scouting is not None:
            cfg.insert_json5("scouting/multicast/enabled", json.dumps(o.multicast_scouting))
        cfg.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", str(DROP_WAIT_US))
        if o.lease_ms is not None:
            cfg.insert_json5("transport/link/tx/lease", str(int(o.lease_ms)))
    except TransportError:
        raise
    except Exception as exc:
        raise TransportError(f"zenoh config override failed ({exc})") from None
    return cfg


@contextlib.contextmanager
def open_session(config):
    """Open a session: ``with open_session(cfg) as session:``, so that it is always closed.

    A close that fails -- Zenoh's "close operation timed out", on a link losing packets, after the
    node's outputs were written -- is logged, not raised: the session is being dropped either way, and a node that did its work must not exit
    with an error for it (an error raised inside the block still propagates)."""
    import zenoh

    try:
        session = zenoh.open(config)
    except Exception as exc:
        raise TransportError(f"cannot open a zenoh session ({exc})") from None
    try:
        yield session
    finally:
        try:
            session.close()
        except zenoh.ZError as exc:
            log.warning("zenoh session close failed (%s); the session is dropped", exc)


@dataclass
class Received:
    """One decoded message in a node's inbox."""

    stream: str
    msg: Message
    recv_ns: int
    size: int


@dataclass
class StreamStats:
    rx: int = 0
    rx_bytes: int = 0
    rx_errors: int = 0
    tx: int = 0
    tx_bytes: int = 0


class NodeIO:
    """A node's Zenoh plumbing over an open session (see the module docstring).

    Args:
        session: an open ``zenoh.Session``.
        keys: the key expressions.
        role, name: this node (its liveliness token is ``keys.alive(role, name)``).
        inbox: the queue decoded messages go to (a new one by default).
        bus: ``"link"`` (the vehicle link) or ``"local"`` (the UAV's same-host bus): a node role of
            :data:`~nvbm.messages.keys.LINK_PUTS` may declare only the publishers and subscribers its
            role's tables list for that bus (the tables the rover's access control is generated from).
    """

    def __init__(self, session, keys: Keys, role: str, name: str, inbox: "queue.Queue[Received] | None" = None,
                 bus: str = "link"):
        import zenoh

        if bus not in ("link", "local"):
            raise TransportError(f"NodeIO bus {bus!r}: expected 'link' or 'local'")
        self.bus = bus

        self._zenoh = zenoh
        self.session = session
        self.keys = keys
        self.role, self.name = role, name
        self.inbox: queue.Queue[Received] = inbox if inbox is not None else queue.Queue()
        self.stats: dict[str, StreamStats] = {}
        self._lock = threading.Lock()
        self._bad_log = RateLimitedLog(log)  # a flood of garbage must not flood the log
        self._entities: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self._status_seq = 0
        self.token = None
        self._status_pub = session.declare_publisher(keys.status(role, name), priority=zenoh.Priority.DATA_LOW)
        self.matching: dict[str, Callable[[], bool]] = {}

    def announce(self) -> None:
        """Declare this node's liveliness token: call it once its subscribers are declared, so that
        whoever waits for the token finds them in place."""
        if self.token is None:
            self.token = self.session.liveliness().declare_token(self.keys.alive(self.role, self.name))

    def _stats(self, stream: str) -> StreamStats:
        s = self.stats.get(stream)
        if s is None:
            s = self.stats.setdefault(stream, StreamStats())
        return s

    # ---------------------------------------------------------------- publish
    def publisher(self, stream: str, key: str, *, express: bool = True, drop: bool = False,
                  priority: str | None = None) -> Callable[[Message], int]:
        """A function ``put(msg) -> bytes sent`` that encodes and publishes on ``key``.

        ``express``: sent at once, not batched with what follows (default). ``drop``: congestion
        control DROP (real-time streams) instead of BLOCK. ``priority``: a :data:`PRIORITIES` name
        (Zenoh's default ``data`` if ``None``); each priority has its own transmission queue on a
        link and the higher one is served first, also where the hub forwards.
        """
        self._check_declared("put", stream, key)
        z = self._zenoh
        cc = z.CongestionControl.DROP if drop else z.CongestionControl.BLOCK
        kw = {}
        if priority is not None:
            if priority not in PRIORITIES:
                raise TransportError(f"publisher {stream!r}: priority {priority!r}, expected one of {PRIORITIES}")
            kw["priority"] = getattr(z.Priority, priority.upper())
        pub = self.session.declare_publisher(key, express=express, congestion_control=cc, **kw)
        self._entities.append(pub)
        self.matching[stream] = lambda: bool(pub.matching_status.matching)
        st = self._stats(stream)

        def put(msg: Message) -> int:
            data = encode(msg)
            pub.put(data)
            st.tx += 1
            st.tx_bytes += len(data)
            return len(data)

        return put

    def heartbeat(self, state: str, t_s: float, counters: dict[str, float]) -> None:
        """Publish this node's :class:`Status` (call about once a second)."""
        c = dict(counters)
        for stream, s in self.stats.items():
            c[f"rx.{stream}"] = s.rx
            c[f"rx_errors.{stream}"] = s.rx_errors
            c[f"tx.{stream}"] = s.tx
        self._status_seq += 1
        self._status_pub.put(encode(Status(self._status_seq, time.time_ns(), self.role, self.name, state,
                                           float(t_s), {k: float(v) for k, v in c.items()})))

    # ---------------------------------------------------------------- subscribe
    def subscribe(self, stream: str, key: str, expect: type[Message] | None = None,
                  callback: Callable[[Received], None] | None = None, limits: WireLimits = DEFAULT_LIMITS) -> None:
        """Decode every sample on ``key`` into the inbox (or hand it to ``callback``, in zenoh's thread);
        ``limits``: the largest batches accepted (a node passes its rig's, :meth:`WireLimits.for_rig`)."""
        self._check_declared("subscribe", stream, key)
        st = self._stats(stream)
        sink = callback or self.inbox.put

        def on_sample(sample) -> None:
            recv_ns = time.time_ns()
            data = sample.payload.to_bytes()
            try:
                msg = decode(data, expect, limits)
            except WireError as exc:
                st.rx_errors += 1
                self._log_bad(stream, str(sample.key_expr), exc)
                return
            st.rx += 1
            st.rx_bytes += len(data)
            try:
                sink(Received(stream, msg, recv_ns, len(data)))
            except Exception:  # a node's callback bug must not kill zenoh's thread silently
                self._bad_log.exception(f"handler/{stream}", "%s/%s: handler for %s failed", self.role, self.name,
                                        stream)

        self._entities.append(self.session.declare_subscriber(key, on_sample))

    def _check_declared(self, what: str, stream: str, key: str) -> None:
        """A node role's publisher or subscriber must be in its table (keys.py), on the table's key: what
        the access control allows is then what the node declares. Roles outside the tables (tools) pass."""
        if self.role not in LINK_PUTS:
            return
        tables = {("put", "link"): LINK_PUTS, ("subscribe", "link"): LINK_SUBS, ("put", "local"): LOCAL_PUTS,
                  ("subscribe", "local"): LOCAL_SUBS}
        allowed = tables[(what, self.bus)].get(self.role, ())
        if stream not in allowed or key != link_key(self.keys, stream):
            raise TransportError(f"{self.role}/{self.name}: {what} {stream!r} on {key!r} on the {self.bus} bus is not in "
                                 f"its role's table (nvbm.messages.keys; allowed: {', '.join(allowed) or 'none'})")

    def watch_alive(self, callback: Callable[[str, str, bool], None]) -> None:
        """``callback(role, name, alive)`` for every liveliness token, present ones first."""
        z = self._zenoh

        def on_token(sample) -> None:
            rn = self.keys.parse_alive(str(sample.key_expr))
            if rn is not None:
                callback(rn[0], rn[1], sample.kind == z.SampleKind.PUT)

        self._entities.append(self.session.liveliness().declare_subscriber(self.keys.all_alive, on_token, history=True))

    def _log_bad(self, stream: str, key: str, exc: Exception) -> None:
        self._bad_log.warning(stream, "%s/%s: dropped a bad payload on %s (%s): %s [%d so far on this stream]",
                              self.role, self.name, stream, key, exc, self._stats(stream).rx_errors)

    def rx_errors(self) -> int:
        return sum(s.rx_errors for s in self.stats.values())

    def close(self) -> None:
        """Undeclare everything (the session itself is closed by its ``with``)."""
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:
                pass
        self._entities.clear()
        for e in (self._status_pub, self.token):
            try:
                if e is not None:
                    e.undeclare()
            except Exception:
                pass


class HopLog:
    """Wall-clock stamps (``time.time_ns()``) along a message's path, summarised as per-hop latencies.

    ``stamps`` names the stamps of one record in path order; ``hops`` maps a hop's name to its
    (from, to) stamps. One record per message (the newest ``max_n`` of each stream kept); all
    stamps of a record are taken on this host's clock, or on hosts whose clocks agree. The records
    of a stream live in a numpy ring (:class:`_Ring`): bounded, 8 bytes a stamp. E.g.
    ``HopLog(("origin", "recv"), {"link": ("origin", "recv")})``, ``add("tdkf", t0_ns, t1_ns)``,
    ``summary()["tdkf"]["link"]["p99"]``.
    """

    def __init__(self, stamps: Sequence[str], hops: dict[str, tuple[str, str]], max_n: int = 200_000):
        self.stamps = tuple(stamps)
        idx = {s: i for i, s in enumerate(self.stamps)}
        bad = [h for h, (a, b) in hops.items() if a not in idx or b not in idx]
        if bad:
            raise ValueError(f"HopLog: hops {bad} name stamps outside {self.stamps}")
        self.hops = {h: (idx[a], idx[b]) for h, (a, b) in hops.items()}
        self.max_n = max_n
        self._rings: dict[str, _Ring] = {}

    def add(self, stream: str, *stamps_ns: int) -> None:
        """One record: ``len(stamps)`` integer ns stamps in the order of ``stamps``."""
        r = self._rings.get(stream)
        if r is None:
            r = self._rings.setdefault(stream, _Ring(len(self.stamps), self.max_n))
        r.add(stamps_ns)

    def summary(self) -> dict[str, dict]:
        """``{stream: {"n": records, hop: {"p50", "p99", "max"} in ms}}`` over the newest ``max_n`` records."""
        out: dict = {}
        for stream, r in list(self._rings.items()):
            a = r.rows()
            if not a.shape[0]:
                continue
            d: dict = {"n": int(a.shape[0])}
            for hop, (i, j) in self.hops.items():
                ms = (a[:, j] - a[:, i]) * 1e-6
                d[hop] = {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
                          "max": float(ms.max())}
            out[stream] = d
        return out


class _Ring:
    """The newest ``max_n`` records of ``width`` int64 stamps: a numpy ring, 8 bytes a stamp.

    The array doubles from 1024 rows up to ``max_n`` (a short stream never holds the bound's
    memory), then the oldest row is overwritten."""

    def __init__(self, width: int, max_n: int):
        self.max_n = max(int(max_n), 1)
        self._a = np.empty((min(1024, self.max_n), width), np.int64)
        self.n = 0  # records kept (<= max_n)
        self._i = 0  # the next row to write

    def add(self, stamps) -> None:
        a = self._a
        if self._i == a.shape[0]:
            if a.shape[0] < self.max_n:
                b = np.empty((min(2 * a.shape[0], self.max_n), a.shape[1]), np.int64)
                b[: a.shape[0]] = a
                self._a = a = b
            else:
                self._i = 0
        a[self._i] = stamps
        self._i += 1
        if self.n < a.shape[0]:
            self.n += 1

    def rows(self) -> np.ndarray:
        """A copy of the records kept (in ring order: the percentiles do not depend on it)."""
        return self._a[: self.n].copy()


def drain(inbox: "queue.Queue[Received]", timeout_s: float, max_items: int = 1000) -> Iterator[Received]:
    """Yield what is in ``inbox``: waits up to ``timeout_s`` for the first item, then takes the rest without waiting."""
    try:
        first = inbox.get(timeout=timeout_s)
    except queue.Empty:
        return
    yield first
    for _ in range(max_items - 1):
        try:
            yield inbox.get_nowait()
        except queue.Empty:
            return


def endpoints(spec: str | Sequence[str] | None) -> tuple[str, ...] | None:
    """Endpoints from a comma list (``None`` stays ``None``)."""
    if spec is None:
        return None
    if isinstance(spec, str):
        return tuple(s.strip() for s in spec.split(",") if s.strip())
    return tuple(spec)
