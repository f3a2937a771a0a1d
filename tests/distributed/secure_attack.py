"""A misbehaving client of the rover, as a process (the netns tests run it inside a namespace).

``python secure_attack.py ENDPOINT --ca CA [--cert CRT] refuse``: try to connect (1.5 s timeout);
prints ``refused`` or ``connected``.
``python secure_attack.py ENDPOINT --ca CA --cert CRT forge KEY KIND N``: connect, wait for the
front end's, back end's and station's tokens, then put N forged messages (KIND ``estimate`` or
``imu``, seq >= FAKE_SEQ) on KEY; prints the count put.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.distributed.secure_helpers import REFUSE_TIMEOUT_MS, client_config, wait_alive  # noqa: E402
from tests.distributed.test_secure_refusals import _fake_estimate, _fake_imu  # noqa: E402

from nvbm.messages.transport import TransportError, open_session  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("endpoint")
    p.add_argument("--ca", type=Path, default=None)
    p.add_argument("--cert", type=Path, default=None)
    p.add_argument("action", choices=("refuse", "forge"))
    p.add_argument("rest", nargs="*")
    a = p.parse_args()
    if a.action == "refuse":
        try:
            with open_session(client_config(a.endpoint, ca=a.ca, cert=a.cert, timeout_ms=REFUSE_TIMEOUT_MS)):
                print("connected", flush=True)
        except TransportError:
            print("refused", flush=True)
        return 0
    key, kind, n = a.rest[0], a.rest[1], int(a.rest[2])
    make = {"estimate": _fake_estimate, "imu": _fake_imu}[kind]
    with open_session(client_config(a.endpoint, ca=a.ca, cert=a.cert, timeout_ms=120_000)) as s:
        wait_alive(s, ("frontend", "backend", "station"))
        pub = s.declare_publisher(key)
        for k in range(n):
            pub.put(make(k))
            time.sleep(0.02)
        time.sleep(0.5)  # let them leave before the session closes
        pub.undeclare()
    print(n, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
