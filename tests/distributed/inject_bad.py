"""Publish malformed and unknown-version payloads on the nvbm keys (run as a separate process).

``python tests/distributed/inject_bad.py ENDPOINT N``: N rounds over imu, tracks, nvbm and the
tdkf estimate: garbage bytes, an unknown schema, a known schema with version 99, a truncated
valid payload. Prints the number of payloads sent.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import msgspec  # noqa: E402

from nvbm.messages.keys import Keys  # noqa: E402
from nvbm.messages.transport import SessionOptions, make_config, open_session  # noqa: E402


def main(endpoint: str, rounds: int) -> int:
    keys = Keys()
    bad = [b"\xc1garbage", msgspec.msgpack.encode(["nvbm.Bogus", 1, []]),
           msgspec.msgpack.encode(["nvbm.ImuBatch", 99, [1, 2]]), msgspec.msgpack.encode(["nvbm.TrackSet", 1, [1]])]
    n = 0
    with open_session(make_config(None, SessionOptions(mode="client", connect=(endpoint,), shared_memory=False))) as s:
        pubs = [s.declare_publisher(k) for k in (keys.imu, keys.tracks, keys.nvbm, keys.estimate("tdkf"))]
        time.sleep(1.0)
        for _ in range(rounds):
            for p in pubs:
                for b in bad:
                    p.put(b)
                    n += 1
            time.sleep(0.05)
        time.sleep(0.3)
        for p in pubs:
            p.undeclare()
    print(n, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], int(sys.argv[2])))
