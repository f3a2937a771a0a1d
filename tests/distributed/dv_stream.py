"""Stream a recording as DV network streams (run as a separate process): dv-processing's ``NetworkWriter``s.

``python tests/distributed/dv_stream.py REC --port P --imu-port Q [--from-s T0] [--until-s T1] [--rate R]``

Two servers on 127.0.0.1, as DV's "Network TCP server" outputs: the events on ``--port`` (an event
stream of the rig's sensor size) and the IMU on ``--imu-port`` (an IMU stream), camera name
``DVXplorer_nvbm``. Timestamps are integer microseconds of the recording's clocks (events: camera;
IMU: the IMU's), accelerometer in g and gyroscope in deg/s (DV's units). The part of the recording
with camera time in ``[T0, T1)`` is converted first (dv-processing's ``EventStore`` is filled event by
event: seconds for a million events), then sent once a client is connected to both servers, paced at
real time x ``--rate``: the IMU sample at camera time ``t`` at wall ``t0 + (t - t_first) / rate``, the
events up to ``t`` just before it, as ``nvbm play`` paces them.

At the end (``T1`` or the recording's end) it waits for the queues to drain (``--drain-s``), prints ``{"dv_stream":
{...}}`` and leaves with ``os._exit``: the servers close with the process, as when DV is stopped
(dv-processing 2.1's ``NetworkWriter`` destructor does not return once a client has been connected).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("recording", type=Path)
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--imu-port", type=int, required=True)
    p.add_argument("--from-s", type=float, default=-np.inf)
    p.add_argument("--until-s", type=float, default=np.inf)
    p.add_argument("--rate", type=float, default=1.0)
    p.add_argument("--wait-s", type=float, default=240.0, help="for the clients")
    p.add_argument("--drain-s", type=float, default=300.0, help="at the end, for the queues to drain")
    a = p.parse_args(argv)

    import dv_processing as dv

    from nvbm.frontend.livesource import imu_to_dv_units
    from nvbm.messages.recording import open_recording

    rec = open_recording(a.recording)
    rig = rec.rig
    imu = rec.imu()
    tc = imu["t"] + rig.camera_imu.time_offset_s
    keep = (tc >= a.from_s) & (tc < a.until_s)
    imu, tc = imu[keep], tc[keep]
    ev = np.concatenate(list(rec.events()))
    ev = ev[(ev["t"] > (tc[0] - 0.005 if a.from_s > -np.inf else -np.inf)) & (ev["t"] <= tc[-1])]
    cut = np.searchsorted(ev["t"], tc, side="right")
    t_us = np.rint(ev["t"] * 1e6).astype(np.int64).tolist()
    xs, ys, ps = ev["x"].tolist(), ev["y"].tolist(), (ev["p"] > 0).tolist()
    stores = []
    k0 = 0
    for k in cut.tolist():  # one store per IMU interval: the events up to that sample
        st = dv.EventStore()
        for i in range(k0, k):
            st.push_back(t_us[i], xs[i], ys[i], ps[i])
        stores.append(st)
        k0 = k
    dvimu = imu_to_dv_units(imu)
    samples = [dv.IMU(int(r[0]), 25.0, *map(float, r[1:7]), 0.0, 0.0, 0.0) for r in dvimu]
    print(json.dumps({"dv_stream_ready": {"events": len(t_us), "imu": len(samples)}}), flush=True)

    cam = rig.camera
    w_ev = dv.io.NetworkWriter("127.0.0.1", a.port, dv.io.Stream.EventStream(0, "events", "DVXplorer_nvbm",
                                                                           (cam.width, cam.height)))
    w_imu = dv.io.NetworkWriter("127.0.0.1", a.imu_port, dv.io.Stream.IMUStream(1, "imu", "DVXplorer_nvbm"))
    t_end = time.monotonic() + a.wait_s
    while (w_ev.getClientCount() < 1 or w_imu.getClientCount() < 1) and time.monotonic() < t_end:
        time.sleep(0.01)
    if w_ev.getClientCount() < 1 or w_imu.getClientCount() < 1:
        print(f"dv_stream: no client on both ports after {a.wait_s:.0f} s", file=sys.stderr, flush=True)
        os._exit(1)
    time.sleep(0.2)  # the client's second connection settles
    print(json.dumps({"dv_stream_start": {"wall_time": time.time()}}), flush=True)
    wall0 = time.perf_counter()
    t0 = float(tc[0])
    late = 0.0
    for j in range(len(samples)):
        delay = wall0 + (float(tc[j]) - t0) / a.rate - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        else:
            late = max(late, -delay)
        if stores[j].size():
            w_ev.writeEvents(stores[j])
        v = dv.IMUPacket().elements
        v.append(samples[j])
        w_imu.writeImu(v)
    t_end = time.monotonic() + a.drain_s  # a loaded host's client can lag seconds behind real time
    while (w_ev.getQueuedPacketCount() or w_imu.getQueuedPacketCount()) and time.monotonic() < t_end:
        time.sleep(0.01)
    queued = w_ev.getQueuedPacketCount() + w_imu.getQueuedPacketCount()
    time.sleep(1.0)  # the last packets leave the sockets
    print(json.dumps({"dv_stream": {"events": len(t_us), "imu": len(samples), "late_ms_max": round(late * 1e3, 1), "queued_at_exit": queued,
                                    "t_first": t0, "t_last": float(tc[-1])}}), flush=True)
    os._exit(0)


if __name__ == "__main__":
    sys.exit(main())
