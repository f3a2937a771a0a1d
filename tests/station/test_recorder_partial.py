"""The station's MCAP is written as ``recording.mcap.partial`` and renamed at a clean end: a station
killed mid-recording (SIGKILL, no clean-up at all) leaves the ``.partial`` with every chunk flushed
before the kill readable, and a station started again in the folder keeps it (moved aside)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from collections import Counter
from pathlib import Path

from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from nvbm.station.recorder import McapRecorder

# A station node over a stand-in for its Zenoh I/O: fed IMU messages as the callbacks would be,
# checkpointed (what its loop does once a second), fed more, then it waits to be killed.
CHILD = textwrap.dedent("""
    import sys, time
    from nvbm.messages.keys import Keys
    from nvbm.messages.transport import Received
    from nvbm.messages.wire import ImuBatch
    from nvbm.station.node import StationNode

    class FakeIO:
        stats = {}
        def subscribe(self, stream, key, cls, callback=None): pass
        def watch_alive(self, cb): pass

    node = StationNode(Keys("nvbm", "uav", "rover"), FakeIO(), sys.argv[1])
    def feed(k0, n):
        for k in range(k0, k0 + n):
            msg = ImuBatch(k, 1000 + k, [k * 0.005], [(0.0, 0.0, 9.81)], [(0.0, 0.0, 0.001 * k)])
            node.handle(Received("imu", msg, 2000 + k, 100))
    feed(0, int(sys.argv[2]))
    node.checkpoint()
    feed(int(sys.argv[2]), 50)  # not checkpointed: may be lost with the kill
    print("ready", flush=True)
    time.sleep(60)
""")


def _messages(path: Path) -> list[Message]:
    """Every message of the complete chunks of a (possibly cut) MCAP file, read sequentially."""
    out = []
    with open(path, "rb") as f:
        records = StreamReader(f, emit_chunks=True).records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except Exception:  # the cut tail
                break
            for r in breakup_chunk(rec) if isinstance(rec, Chunk) else [rec]:
                if isinstance(r, Message):
                    out.append(r)
    return out


def _imu_seqs(msgs: list[Message]) -> list[int]:
    """The sequence numbers of the IMU channel's messages (the station's Foxglove view writes a few of its own)."""
    imu = Counter(m.channel_id for m in msgs).most_common(1)[0][0]
    return sorted(m.sequence for m in msgs if m.channel_id == imu)


def _kill_station_mid_recording(out: Path, n: int) -> None:
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(out), str(n)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        os.kill(p.pid, signal.SIGKILL)
    finally:
        p.wait(timeout=30)


def test_killed_station_leaves_a_readable_partial_mcap(tmp_path):
    out = tmp_path / "live"
    _kill_station_mid_recording(out, 400)
    assert not (out / "recording.mcap").exists()
    part = out / "recording.mcap.partial"
    msgs = _messages(part)
    seq = _imu_seqs(msgs)
    assert seq[:400] == list(range(1, 401))  # everything before the checkpoint, in order
    # a station started again in the same folder keeps the killed one's recording
    with McapRecorder(out / "recording.mcap") as rec:
        rec.link_event("uav", "frontend", True, 1)
    assert (out / "recording.mcap").is_file() and not part.exists()
    aside = out / "recording.1.mcap.partial"
    assert _imu_seqs(_messages(aside))[:400] == list(range(1, 401))


def test_a_clean_close_renames_the_partial(tmp_path):
    path = tmp_path / "r.mcap"
    rec = McapRecorder(path)
    rec.link_event("uav", "frontend", True, 1)
    assert path.with_name("r.mcap.partial").is_file() and not path.exists()
    rec.close()
    assert path.is_file() and not path.with_name("r.mcap.partial").exists()
    assert len(_messages(path)) == 1
