"""Front-end detection blocks: latency of the GMM + BIC sweep (fast vs scikit-learn), throughput of
the transition detector, and per-window cost of identification and centroids.

    python bench/clustering.py [--windows 20] [--sk-windows 8] [--seconds 0.5]

Prints figures only (no pass/fail): medians and 99th percentiles over seeded synthetic windows.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "frontend"))  # the synthetic event generator of the tests
sys.path.insert(0, str(REPO))  # before bench/ (the script's folder): bench/frontend.py is no package

from nvbm.frontend.centroids import blob_centroid  # noqa: E402
from nvbm.frontend.clustering import fit_gmm_bic, fit_gmm_bic_sklearn  # noqa: E402
from nvbm.frontend.identify import LandmarkIdentifier  # noqa: E402
from nvbm.frontend.transitions import TransitionDetector  # noqa: E402
from frontend_synth import Led, SensorModel, scene_events, transition_like_freqs  # noqa: E402

PAPER = (200.0, 250.0, 300.0, 350.0, 400.0, 500.0, 600.0)


def _windows(n_total: int, count: int, seed: int):
    """Windows as the identifier feeds the GMM: 7 landmarks, 3-4-period transitions, 30 us jitter."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        share = rng.dirichlet(np.full(7, 4.0))
        counts = np.maximum((share * n_total).astype(int), 5)
        out.append(transition_like_freqs(rng, PAPER, counts, jitter_s=30e-6, periods=(3, 4)))
    return out


def _time(fn, xs, repeat=1):
    ts = []
    for x in xs:
        best = np.inf
        for _ in range(repeat):
            t = time.perf_counter()
            fn(x)
            best = min(best, time.perf_counter() - t)
        ts.append(best)
    return np.asarray(ts)


def bench_gmm(n_windows: int, n_sk: int) -> None:
    print("GMM + BIC sweep, J = 1..10, per window (7 landmarks, 3-4-period transitions, 30 us jitter)")
    print(f"{'N':>6} {'fast median':>12} {'fast p99':>10} {'sklearn median':>15} {'sklearn p99':>12}"
          f" {'speed-up':>9} {'same J':>7} {'+means<0.5Hz':>13} {'fast BIC<=sk+2':>15}")
    for n in (200, 1000, 5000):
        ws = _windows(n, n_windows, seed=n)
        fit_gmm_bic(ws[0])  # warm caches
        tf = _time(fit_gmm_bic, ws, repeat=3)
        tsk = _time(fit_gmm_bic_sklearn, ws[:n_sk])
        same = close = not_worse = 0
        for f in ws[:n_sk]:
            a, b = fit_gmm_bic(f), fit_gmm_bic_sklearn(f)
            not_worse += bool(a.bic.min() <= b.bic.min() + 2.0)
            if a.n_components == b.n_components:
                same += 1
                close += bool(np.max(np.abs(a.means - b.means)) < 0.5)
        print(f"{n:>6} {np.median(tf) * 1e3:>9.2f} ms {np.percentile(tf, 99) * 1e3:>7.2f} ms"
              f" {np.median(tsk) * 1e3:>12.1f} ms {np.percentile(tsk, 99) * 1e3:>9.1f} ms"
              f" {np.median(tsk) / np.median(tf):>8.0f}x {same:>3}/{n_sk:<3} {close:>7}/{n_sk:<3}"
              f" {not_worse:>9}/{n_sk:<3}")


def _scene(seconds: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    leds = [Led(f, 60 + 80 * i, 60 + 50 * i, sigma_px=4.0, phase_s=rng.uniform(0, 0.005))
            for i, f in enumerate(PAPER)]
    return scene_events(rng, leds, 0.0, seconds, SensorModel(jitter_s=30e-6), background_hz=300_000.0)


def bench_frontend(seconds: float) -> None:
    ev = _scene(seconds)
    rate = ev.shape[0] / seconds
    edges = np.searchsorted(ev["t"], np.arange(0.0, seconds + 1e-9, 0.01))
    batches = [ev[a:b] for a, b in zip(edges[:-1], edges[1:])]
    best = np.inf
    for _ in range(3):
        det = TransitionDetector(640, 480)
        t = time.perf_counter()
        trs = [det(b) for b in batches]
        best = min(best, time.perf_counter() - t)
    n_tr = sum(t.shape[0] for t in trs)
    print(f"\nTransitionDetector: {ev.shape[0]} events over {seconds:.2f} s ({rate / 1e6:.2f} M ev/s),"
          f" 10 ms batches: {ev.shape[0] / best / 1e6:.1f} M ev/s processed = {seconds / best:.1f}x real time;"
          f" {n_tr} transitions")
    ident = LandmarkIdentifier(np.asarray(PAPER), np.arange(1, 8))
    t_id, t_c, n_ids = [], [], 0
    for w in trs[1:]:
        t = time.perf_counter()
        ids = ident(w)
        t_id.append(time.perf_counter() - t)
        for r in ids:
            m = w[r.member]
            t = time.perf_counter()
            blob_centroid(m["x"], m["y"], 640, 480)
            t_c.append(time.perf_counter() - t)
        n_ids += len(ids)
    sizes = [w.shape[0] for w in trs[1:]]
    print(f"LandmarkIdentifier: {np.median(sizes):.0f} transitions/window, {n_ids / len(t_id):.2f}"
          f" landmarks/window: median {np.median(t_id) * 1e3:.2f} ms, p99 {np.percentile(t_id, 99) * 1e3:.2f} ms"
          " per window")
    print(f"blob_centroid: median {np.median(t_c) * 1e6:.0f} us, p99 {np.percentile(t_c, 99) * 1e6:.0f} us"
          " per landmark")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=20, help="windows per N for the fast path")
    ap.add_argument("--sk-windows", type=int, default=8, help="windows per N for scikit-learn (slow)")
    ap.add_argument("--seconds", type=float, default=0.5, help="length of the event scene")
    a = ap.parse_args()
    bench_gmm(a.windows, a.sk_windows)
    bench_frontend(a.seconds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
