"""Publish bad input on the nvbm keys (run as a separate process), once the nodes are listening.

``python tests/distributed/inject_bad.py ENDPOINT [--rounds N] [--imu-times T,T,...] [--big-imu N]
[--mismatch] [--peer] [--wait-for ROLES]``

- ``--rounds N``: N rounds over imu, tracks, nvbm and the tdkf estimate of garbage bytes, an
  unknown schema, a known schema with version 99 and a truncated valid payload (16 payloads a round);
- ``--imu-times``: one single-sample IMU batch on the IMU key per time (``1e300``, ``1e6``, ``nan``);
- ``--big-imu N``: one valid IMU batch of N samples (5 ms apart);
- ``--mismatch``: one IMU batch with 2 times and 1 acceleration;
- ``--after-imu N``: send only once the back end's heartbeat says it took in N IMU samples (during a
  replay, whatever the host's load);
- ``--drain N``: send nothing; wait until the front end's heartbeat says it took in N IMU samples (a
  loaded host's front end can lag seconds behind the player), then half a second more.

It first waits (up to ``--wait-s``) for the liveliness token of every role in ``--wait-for``
(``nvbm/alive/<role>/*``, as ``nvbm play --wait-for`` does) and for each publisher to match a
subscriber: a node announces its token only once its subscribers are declared (after a front
end's warm-up), so nothing is sent before anyone listens. ``--peer``: connect as a peer (the
front end's local bus) instead of a client of the hub. Prints the number of payloads sent.

The tests start it with :func:`start` and read its count with :func:`sent`; :func:`drain` waits for
a lagging front end before the nodes are stopped.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

from nvbm.messages.events import make_imu
from nvbm.messages.keys import Keys
from nvbm.messages.transport import SessionOptions, make_config, open_session
from nvbm.messages.wire import ImuBatch, Status, decode, encode, imu_batch
from nvbm.play import wait_for_roles


def start(endpoint: str, *args: str, peer: bool = False,
          wait_for: str = "frontend,backend,station") -> subprocess.Popen:
    """This script as a process (``args``: its options)."""
    argv = [sys.executable, str(Path(__file__).resolve()), endpoint, "--wait-for", wait_for, *args]
    return subprocess.Popen(argv + (["--peer"] if peer else []), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def sent(p: subprocess.Popen, timeout_s: float = 150.0) -> int:
    """The count a :func:`start` process printed (it must have succeeded)."""
    out, err = p.communicate(timeout=timeout_s)
    if p.returncode != 0:
        raise AssertionError(f"inject_bad.py failed ({p.returncode}): {err[-2000:]}")
    return int(out.split()[-1])


def drain(hub: str, n_imu: int) -> None:
    """Wait until the front end took in ``n_imu`` IMU samples (it can lag the player on a loaded host)."""
    got = sent(start(hub, "--drain", str(n_imu)))
    if got < n_imu:
        raise AssertionError(f"the front end took in {got} of {n_imu} IMU samples")


def _payloads(a: argparse.Namespace, keys: Keys) -> list[tuple[str, bytes]]:
    """(key, payload) in the order they are sent, built before connecting (a big batch takes a while)."""
    out: list[tuple[str, bytes]] = []
    g = [0.0, 0.0, 9.81]
    for k, t in enumerate(float(x) for x in a.imu_times.split(",") if x.strip()):
        out.append((keys.imu, encode(ImuBatch(900_000 + k, time.time_ns(), [t], [tuple(g)], [(0.0, 0.0, 0.0)]))))
    if a.big_imu:
        n = a.big_imu
        out.append((keys.imu, encode(imu_batch(make_imu(np.arange(n) * 0.005, np.tile(g, (n, 1)), np.zeros((n, 3))),
                                               910_000, time.time_ns()))))
    if a.mismatch:
        two_times_one_accel = ImuBatch(920_000, time.time_ns(), [0.0, 0.005], [tuple(g)], [(0.0, 0.0, 0.0)] * 2)
        out.append((keys.imu, encode(two_times_one_accel)))
    bad = [b"\xc1garbage", msgspec.msgpack.encode(["nvbm.Bogus", 1, []]),
           msgspec.msgpack.encode(["nvbm.ImuBatch", 99, [1, 2]]), msgspec.msgpack.encode(["nvbm.TrackSet", 1, [1]])]
    for _ in range(a.rounds):
        for key in (keys.imu, keys.tracks, keys.nvbm, keys.estimate("tdkf")):
            out += [(key, b) for b in bad]
        out.append(("", b""))  # a pause between rounds
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("endpoint")
    p.add_argument("--rounds", type=int, default=0)
    p.add_argument("--imu-times", default="")
    p.add_argument("--big-imu", type=int, default=0)
    p.add_argument("--mismatch", action="store_true")
    p.add_argument("--after-imu", type=int, default=0)
    p.add_argument("--drain", type=int, default=0)
    p.add_argument("--peer", action="store_true")
    p.add_argument("--wait-for", default="frontend,backend,station")
    p.add_argument("--wait-s", type=float, default=120.0)
    a = p.parse_args(argv)
    keys = Keys()
    todo = _payloads(a, keys)
    mode = "peer" if a.peer else "client"
    seen: dict = {}
    n = 0
    with open_session(make_config(None, SessionOptions(mode=mode, connect=(a.endpoint,), shared_memory=False))) as s:
        import zenoh

        def on_token(sample) -> None:
            rn = keys.parse_alive(str(sample.key_expr))
            if rn is not None:
                seen[rn] = sample.kind == zenoh.SampleKind.PUT

        sub = s.liveliness().declare_subscriber(keys.all_alive, on_token, history=True)
        roles = tuple(r for r in a.wait_for.split(",") if r)
        if not wait_for_roles(seen, roles, a.wait_s, threading.Event()):
            print(f"inject_bad: {roles} not all alive after {a.wait_s:.0f} s: {seen}", file=sys.stderr)
            return 1
        if a.drain:
            got = _wait_imu(s, keys, "frontend", a.drain, a.wait_s)
            time.sleep(0.5)  # the back end's and the station's share
            print(got, flush=True)
            return 0 if got >= a.drain else 1
        if a.after_imu and _wait_imu(s, keys, "backend", a.after_imu, a.wait_s) < a.after_imu:
            print(f"inject_bad: the back end took in fewer than {a.after_imu} IMU samples", file=sys.stderr)
            return 1
        # BLOCK: each payload is delivered (the tests count them), never dropped on a busy queue
        pubs = {k: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in {k for k, _b in todo if k}}
        t_end = time.monotonic() + a.wait_s
        while not all(pb.matching_status.matching for pb in pubs.values()) and time.monotonic() < t_end:
            time.sleep(0.02)
        for key, payload in todo:
            if not key:
                time.sleep(0.05)
                continue
            pubs[key].put(payload)
            n += 1
        time.sleep(0.3)  # let them leave before the session closes
        for pb in pubs.values():
            pb.undeclare()
        sub.undeclare()
    print(n, flush=True)
    return 0


def _wait_imu(session, keys: Keys, role: str, n_imu: int, wait_s: float) -> int:
    """Wait (at most ``wait_s``) until a heartbeat of ``role`` counts ``n_imu`` IMU samples; returns its count."""
    got = [0.0]

    def on_status(sample) -> None:
        msg = decode(sample.payload.to_bytes(), Status)
        got[0] = max(got[0], msg.counters.get("imu", 0.0))

    sub = session.declare_subscriber(keys.status(role, "*"), on_status)
    t_end = time.monotonic() + wait_s
    while got[0] < n_imu and time.monotonic() < t_end:
        time.sleep(0.05)
    sub.undeclare()
    return int(got[0])


if __name__ == "__main__":
    sys.exit(main())
