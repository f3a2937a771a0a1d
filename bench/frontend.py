"""Whole-front-end throughput on simulated ``paper-square``, and per-window clustering latency
beside scikit-learn's GaussianMixture sweep on the same windows.

Prints events/s and the real-time factor of the front end alone (transitions, GMM+BIC, blobs,
LTKF; one core), then the median / p99 time per 10 ms window of the production clustering
(``fit_gmm_bic``) and of the scikit-learn reference (``fit_gmm_bic_sklearn``, J = 1..10) on a
sample of those windows, with the speed-up and the agreement of J_opt and of the means.

    .venv/bin/python bench/frontend.py [--duration 20] [--seed 0] [--sklearn-windows 40]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nvbm.frontend.clustering import fit_gmm_bic, fit_gmm_bic_sklearn  # noqa: E402
from nvbm.frontend.identify import LandmarkIdentifier  # noqa: E402
from nvbm.frontend.pipeline import FrontEnd  # noqa: E402
from nvbm.frontend.transitions import TransitionDetector  # noqa: E402
from nvbm.messages.recording import open_recording  # noqa: E402
from nvbm.runner import run_offline  # noqa: E402
from nvbm.sim.generate import run_sim  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sklearn-windows", type=int, default=40)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rec_dir = run_sim("paper-square", Path(tmp) / "rec", seed=args.seed, duration_s=args.duration, fmt="npz",
                          progress=False)
        print(f"simulated paper-square {args.duration:g} s in {time.perf_counter() - t0:.1f} s")
        rec = open_recording(rec_dir)
        # 1. the front end itself: events in memory, fed as the runner feeds it, CPU time, best of 3
        batches = list(rec.events(batch_events=200_000))
        imu = rec.imu()
        t_imu = imu["t"] + rec.rig.camera_imu.time_offset_s
        n_ev = sum(b.shape[0] for b in batches)
        t_span = float(batches[-1]["t"][-1] - batches[0]["t"][0])
        best = np.inf
        for _ in range(3):
            fe = FrontEnd(rec.rig)
            c0, k = time.process_time(), 0
            for b in batches:
                fe.process_events(b, close_windows=False)
                k_end = int(np.searchsorted(t_imu, float(b["t"][-1]), side="right"))
                for j in range(k, k_end):
                    fe.process_imu(imu[j : j + 1])
                k = k_end
            fe.flush()
            best = min(best, time.process_time() - c0)
        print(f"front end (events in memory, one core, CPU time best of 3): {n_ev:,} events in {best:.2f} s = "
              f"{n_ev / best / 1e6:.2f} Mev/s, real-time factor {t_span / best:.1f}x (target >= 10x)")
        # 2. the whole `nvbm run --estimators none`: reading the events, writing CSV and MCAP, the report
        res = run_offline(rec, Path(tmp) / "out", estimators=())
        print(f"nvbm run --estimators none (with file I/O, wall): {res.wall_s:.2f} s, "
              f"real-time factor {res.realtime_factor:.1f}x")
        for name, t in res.report["timing_ms"].items():
            print(f"  {name:14s} calls {t['calls']:6d}  mean {t['mean_ms']:.3f} ms  p99 {t['p99_ms']:.3f} ms")

        # the same windows for both clusterings
        det = TransitionDetector(rec.rig.camera.width, rec.rig.camera.height)
        trs = np.concatenate([det(b) for b in rec.events(batch_events=500_000)])
        edges = np.arange(np.floor(trs["t"][0] / 0.01), np.ceil(trs["t"][-1] / 0.01) + 1) * 0.01
        idx = np.searchsorted(trs["t"], edges)
        # what the identifier feeds the mixture: in-band transitions measured over >= 3 periods
        ident = LandmarkIdentifier(rec.rig.frequencies_hz, rec.rig.landmark_ids)
        lo, hi = ident.band_hz
        keep = (trs["f"] >= lo) & (trs["f"] <= hi) & (trs["periods"] >= ident.cluster_min_periods)
        windows = [trs["f"][a:b][keep[a:b]] for a, b in zip(idx[:-1], idx[1:])]
        windows = [w for w in windows if w.size >= 10]
        ours = []
        for w in windows:
            t1 = time.perf_counter()
            fit_gmm_bic(w)
            ours.append(time.perf_counter() - t1)
        ours_ms = np.asarray(ours) * 1e3
        rng = np.random.default_rng(0)
        pick = rng.choice(len(windows), size=min(args.sklearn_windows, len(windows)), replace=False)
        ref_ms, same_j, dmu = [], 0, []
        for i in pick:
            t1 = time.perf_counter()
            ref = fit_gmm_bic_sklearn(windows[i])
            ref_ms.append((time.perf_counter() - t1) * 1e3)
            fit = fit_gmm_bic(windows[i])
            if fit.n_components == ref.n_components:
                same_j += 1
                dmu.append(np.abs(np.sort(fit.means) - np.sort(ref.means)).max())
        ref_ms = np.asarray(ref_ms)
        n = np.array([w.size for w in windows])
        print(f"clustering, {len(windows)} windows (N median {int(np.median(n))}, max {n.max()} transitions):")
        print(f"  fit_gmm_bic          median {np.median(ours_ms):.3f} ms  p99 {np.percentile(ours_ms, 99):.3f} ms (target median <= 1 ms)")
        print(f"  sklearn J=1..10      median {np.median(ref_ms):.1f} ms  p99 {np.percentile(ref_ms, 99):.1f} ms  ({len(pick)} windows)")
        print(f"  speed-up (median)    {np.median(ref_ms) / np.median(ours_ms):.0f}x")
        print(f"  same J_opt           {same_j}/{len(pick)}; max |mean diff| when same: "
              f"{(max(dmu) if dmu else float('nan')):.3f} Hz (target 0.5 Hz)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
