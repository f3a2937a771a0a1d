"""Per-message costs of the ground station's hot paths, each beside the form it replaced.

    .venv/bin/python bench/station.py [--n 5000]

- JSON of a recorded message (``station/recorder.py``'s ``_json_encode``): msgspec's encoder
  against ``json.dumps`` and the pre-built ``json.JSONEncoder(check_circular=False)``, for an IMU
  message (one sample) and a smoother estimate (with its 6x6 covariance), from ``to_builtins``.
- An MCAP channel's schema (``McapRecorder._channel``): looked up once registered, against
  building it (``json_schema`` + ``json.dumps``) for every message.
- The rate window of a stream (``StationState.on_stream``, 2 s at 200 Hz = 400 stamps): a deque
  dropped from the front, against a ``searchsorted`` over the list of stamps and a slice delete.

Prints microseconds per message (best of 5 rounds); asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# the repo root before bench/ (the script's folder, where this file would shadow the package)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nvbm.messages.wire import Estimate, ImuBatch, to_builtins  # noqa: E402
from nvbm.station.live import RATE_WINDOW_S, StationState  # noqa: E402
from nvbm.station.recorder import McapRecorder, _json_encode, json_schema  # noqa: E402


def us_per_call(fn, n: int, rounds: int = 5) -> float:
    fn()
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def messages(rng: np.random.Generator) -> dict[str, object]:
    q = rng.normal(size=4)
    q = tuple((q / np.linalg.norm(q)).tolist())
    return {
        "IMU message (1 sample)": ImuBatch(1, 10, [0.005], [tuple(rng.normal(size=3).tolist())],
                                           [tuple(rng.normal(size=3).tolist())]),
        "smoother estimate": Estimate(6, 60, "smoother", 0.02, (1.0, 2.0, 3.0), q, (0.1, 0.2, 0.3),
                                      rng.normal(size=9).tolist(), 2, 4, 2.5, 55,
                                      cov_pose=rng.normal(size=36).tolist()),
    }


def json_figures(n: int) -> None:
    prebuilt = json.JSONEncoder(check_circular=False).encode
    print("| message | msgspec (us) | json.dumps (us) | JSONEncoder(check_circular=False) (us) | ratio dumps/msgspec |")
    print("|---|---|---|---|---|")
    for name, msg in messages(np.random.default_rng(0)).items():
        obj = to_builtins(msg)
        ours = us_per_call(lambda: _json_encode(obj), n)
        dumps = us_per_call(lambda: json.dumps(obj).encode(), n)
        pre = us_per_call(lambda: prebuilt(obj).encode(), n)
        print(f"| {name} | {ours:.2f} | {dumps:.2f} | {pre:.2f} | {dumps / ours:.1f}x |")


def schema_figures(n: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        rec = McapRecorder(Path(tmp) / "bench.mcap")
        try:
            rec._channel("/estimate/smoother", Estimate.SCHEMA, lambda: json_schema(Estimate))
            cached = us_per_call(lambda: rec._channel("/estimate/smoother", Estimate.SCHEMA,
                                                      lambda: json_schema(Estimate)), n)
        finally:
            rec.close()
    built = us_per_call(lambda: json.dumps(json_schema(Estimate)).encode(), max(n // 20, 100))
    print(f"\nMCAP channel of an estimate: looked up {cached:.2f} us; schema built per message {built:.1f} us")


def rate_window_figures(n: int) -> None:
    period_ns = 5_000_000  # 200 Hz
    window = int(RATE_WINDOW_S * 1e9 / period_ns)
    state = StationState()
    stamp = [0]

    def deque_step():
        stamp[0] += period_ns
        state.on_stream("imu", 100, stamp[0])

    recent: list = [(k * period_ns, 100) for k in range(window)]
    t_list = [window * period_ns]

    def list_step():  # the form it replaced: a search over the whole window, a slice delete
        t_list[0] += period_ns
        recent.append((t_list[0], 100))
        if len(recent) > 64 and recent[0][0] < t_list[0] - RATE_WINDOW_S * 1e9:
            cut = int(np.searchsorted([r[0] for r in recent], t_list[0] - RATE_WINDOW_S * 1e9))
            del recent[:cut]

    for _ in range(window + 10):
        deque_step()
    ours = us_per_call(deque_step, n)
    old = us_per_call(list_step, n)
    print(f"\nrate window ({window} stamps): deque {ours:.2f} us a message; list + searchsorted {old:.1f} us")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000, help="calls per round")
    args = ap.parse_args()
    json_figures(args.n)
    schema_figures(args.n)
    rate_window_figures(args.n)
    return 0


if __name__ == "__main__":
    sys.exit(main())
