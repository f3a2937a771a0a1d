"""Front-end throughput against the scene's event rate, with and without region-of-interest gating.

In one run (events in memory, one thread, compilation excluded by a warm-up pass, CPU time of this
process): the front end alone (``FrontEnd``: transitions, identification, centroids, LTKF; fed as
``nvbm run`` feeds it) on

- the reference, simulated ``paper-square`` (no texture), with and without gating;
- dense scenes at total event rates 0.5, 2, 5, 10 and 20 Mev/s, with and without gating: a slice of
  the same recording plus clutter. ``--clutter standin`` (default until the simulator's texture is
  on main): uniformly random background events and moving-edge-like clusters (straight edges
  sweeping the sensor, each firing along its length), added in memory; ``--clutter texture``: the
  simulator's textured ground (``run_sim(..., texture_rate_mevs=X)``). A rate at or below the
  recording's own is the recording alone (the table says the actual rate).

"gated" is the default configuration: a scene whose boxes hold most of its events is left ungated
(``FrontEndConfig.roi_max_share``), and with ``--feedback truth`` the periodic full-frame pass runs
one window in ``full_frame_every_pose``. For each: Mev/s, real-time factor, identification (% of (window, landmark in view) pairs with a
correct NVBM; wrong: NVBMs > 5 px from their landmark's true pixel), the mean centroid error (px,
against the simulator's 1 kHz raw pixel truth) and the entry latency (ms from a landmark's
centre entering the view, or coming back from an occlusion, to its first correct NVBM: max and
median over the entries the run sees), and the gating's counters. ``--feedback truth`` hands the
front end the true pose and velocity at every IMU sample (as the back end's feedback would),
which the gating uses to expect entering landmarks.

    NUMBA_NUM_THREADS=1 .venv/bin/python bench/frontend.py [--duration 14] [--dense-start 11.8]
        [--dense-duration 2] [--rates 0.5,2,5,10,20] [--clutter standin|texture] [--feedback none|truth]
        [--profile]
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")  # one thread: before numba is imported

import argparse  # noqa: E402
import cProfile  # noqa: E402
import pstats  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nvbm.frontend.pipeline import FrontEnd, FrontEndConfig  # noqa: E402
from nvbm.messages.events import EVENT_DTYPE  # noqa: E402
from nvbm.messages.feedback import BackendFeedback  # noqa: E402
from nvbm.messages.recording import open_recording  # noqa: E402
from nvbm.sim.generate import run_sim  # noqa: E402

WRONG_PX = 5.0
EDGE_MARGIN_PX = 3.0


def standin_clutter(t0: float, t1: float, rate_mevs: float, width: int, height: int, seed: int,
                    chunk_s: float = 0.05) -> np.ndarray:
    """Clutter events over ``[t0, t1)`` at ``rate_mevs`` (Mev/s), time-ordered ``EVENT_DTYPE``: half
    uniformly random pixels and polarities, half moving-edge-like clusters (40 straight edges of
    60-200 px sweeping the sensor at 100-800 px/s, each event on a random point of an edge, its
    polarity the edge's sign)."""
    rng = np.random.default_rng(seed)
    n_edges = 40
    ang = rng.uniform(0, np.pi, n_edges)
    length = rng.uniform(60, 200, n_edges)
    speed = rng.uniform(100, 800, n_edges)
    heading = rng.uniform(0, 2 * np.pi, n_edges)
    c0 = np.column_stack([rng.uniform(0, width, n_edges), rng.uniform(0, height, n_edges)])
    sign = rng.integers(0, 2, n_edges)
    out = []
    t = t0
    while t < t1:
        te = min(t + chunk_s, t1)
        n = int(rng.poisson(rate_mevs * 1e6 * (te - t)))
        ev = np.empty(n, EVENT_DTYPE)
        ev["t"] = np.sort(rng.uniform(t, te, n))
        half = n // 2
        ev["x"][:half] = rng.integers(0, width, half)
        ev["y"][:half] = rng.integers(0, height, half)
        ev["p"][:half] = rng.integers(0, 2, half)
        k = rng.integers(0, n_edges, n - half)
        tt = ev["t"][half:]
        s = rng.uniform(-0.5, 0.5, n - half) * length[k]
        cx = c0[k, 0] + np.cos(heading[k]) * speed[k] * (tt - t0)
        cy = c0[k, 1] + np.sin(heading[k]) * speed[k] * (tt - t0)
        x = np.mod(cx + s * np.cos(ang[k]), width)
        y = np.mod(cy + s * np.sin(ang[k]), height)
        ev["x"][half:] = x.astype(np.uint16)
        ev["y"][half:] = y.astype(np.uint16)
        ev["p"][half:] = sign[k]
        order = np.argsort(ev["t"], kind="stable")
        out.append(ev[order])
        t = te
    return np.concatenate(out) if out else np.empty(0, EVENT_DTYPE)


def merge(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Two time-ordered event arrays merged in time order."""
    ev = np.concatenate([a, b])
    return ev[np.argsort(ev["t"], kind="stable")]


class Truth:
    """The simulator's 1 kHz raw pixel truth (``truth_projections.npz``) and its ground-truth poses."""

    def __init__(self, rec_dir: Path, rec):
        z = np.load(rec_dir / "truth_projections.npz")
        self.t, self.ids = z["t"], [int(i) for i in z["landmark_ids"]]
        self.u, self.v, self.vis = z["u"].astype(np.float64), z["v"].astype(np.float64), z["visible"]
        cam = rec.rig.camera
        m = EDGE_MARGIN_PX
        inside = (self.u >= m - 0.5) & (self.u <= cam.width - 0.5 - m) & (self.v >= m - 0.5) & (self.v <= cam.height - 0.5 - m)
        self.vis = self.vis & inside
        self.gt = rec.groundtruth()

    def score(self, nv: np.ndarray, t_lo: float, t_hi: float, window_s: float = 0.01) -> dict:
        """Identification, wrong ids, centroid error over windows ending in ``[t_lo, t_hi]``, entry latency."""
        col = {i: k for k, i in enumerate(self.ids)}
        ends = np.arange(np.ceil(t_lo / window_s), np.floor(t_hi / window_s) + 1) * window_s
        kt = np.clip(np.rint(ends * 1000).astype(int) - int(round(self.t[0] * 1000)), 0, self.t.size - 1)
        vis = self.vis[kt]  # (W, M)
        got = np.zeros_like(vis)
        sel = (nv["t"] >= t_lo - 1e-9) & (nv["t"] <= t_hi + 1e-9)
        nv = nv[sel]
        k = np.array([col[int(i)] for i in nv["landmark_id"]], dtype=int)
        tu = np.array([np.interp(nv["t"], self.t, self.u[:, j]) for j in range(len(self.ids))]).T
        tv = np.array([np.interp(nv["t"], self.t, self.v[:, j]) for j in range(len(self.ids))]).T
        r = np.arange(nv.shape[0])
        err = np.hypot(nv["u_px"] - tu[r, k], nv["v_px"] - tv[r, k]) if nv.shape[0] else np.empty(0)
        ok = err <= WRONG_PX
        wi = np.rint(nv["t"] / window_s).astype(int) - int(np.rint(ends[0] / window_s))
        inw = (wi >= 0) & (wi < ends.size) & ok
        got[wi[inw], k[inw]] = True
        # entries: a landmark's centre comes into view (after >= 20 ms out of it) and stays >= 60 ms
        lat = []
        for j, i in enumerate(self.ids):
            v = self.vis[:, j]
            rise = np.flatnonzero(~v[:-1] & v[1:]) + 1
            for s in rise:
                if s < 20 or v[s - 20:s].any() or not v[s:s + 60].all():
                    continue
                te = self.t[s]
                if te < t_lo + 0.05 or te > t_hi - 0.06:
                    continue
                mine = nv["t"][(k == j) & ok & (nv["t"] >= te)]
                lat.append((mine[0] - te) * 1e3 if mine.size else np.inf)
        n_pairs = int(vis.sum())
        return {
            "identified": float((got & vis).sum() / n_pairs) if n_pairs else float("nan"),
            "wrong": int((~ok).sum()),
            "centroid_px": float(err[ok].mean()) if ok.any() else float("nan"),
            "entries": len(lat),
            "entry_max_ms": float(max(lat)) if lat else float("nan"),
            "entry_median_ms": float(np.median(lat)) if lat else float("nan"),
        }

    def feedback_at(self, t_cam: float) -> BackendFeedback:
        gt = self.gt
        from scipy.spatial.transform import Rotation, Slerp

        k = int(np.clip(np.searchsorted(gt["t"], t_cam), 1, gt.shape[0] - 1))
        a, b = gt[k - 1], gt[k]
        w = (t_cam - a["t"]) / (b["t"] - a["t"])
        p = np.array([(1 - w) * a[c] + w * b[c] for c in ("px", "py", "pz")])
        v = np.array([(b[c] - a[c]) / (b["t"] - a["t"]) for c in ("px", "py", "pz")])
        R = Slerp([0, 1], Rotation.from_quat([[a[c] for c in ("qx", "qy", "qz", "qw")],
                                              [b[c] for c in ("qx", "qy", "qz", "qw")]]))([w]).as_matrix()[0]
        return BackendFeedback(t_cam, R, p, v)


def run_front_end(rig, ev: np.ndarray, imu: np.ndarray, config: FrontEndConfig, truth: Truth | None = None,
                  batch: int = 200_000, profile: bool = False):
    """Feed ``ev`` and ``imu`` as ``nvbm run`` does; returns (nvbms, CPU seconds, front end)."""
    fe = FrontEnd(rig, config)
    t_imu = imu["t"] + rig.camera_imu.time_offset_s
    k = int(np.searchsorted(t_imu, ev["t"][0], side="left"))
    out = []
    fb_cache = {}
    if truth is not None:  # poses computed before the clock starts: the back end is not being measured
        t_last = float(ev["t"][-1])
        for j in range(k, imu.shape[0]):
            if t_imu[j] > t_last + 0.02:
                break
            fb_cache[j] = truth.feedback_at(float(t_imu[j]))
    pr = cProfile.Profile() if profile else None
    if pr is not None:
        pr.enable()
    c0 = time.process_time()
    for s in range(0, ev.shape[0], batch):
        b = ev[s:s + batch]
        fe.process_events(b, close_windows=False)
        k_end = int(np.searchsorted(t_imu, float(b["t"][-1]), side="right"))
        for j in range(k, k_end):
            out.append(fe.process_imu(imu[j:j + 1]).nvbms)
            if truth is not None:
                fe.set_estimate(fb_cache.get(j))
        k = k_end
    out.append(fe.flush().nvbms)
    cpu = time.process_time() - c0
    if pr is not None:
        pr.disable()
        pstats.Stats(pr).sort_stats("tottime").print_stats(18)
    nv = [o for o in out if o.shape[0]]
    return (np.concatenate(nv) if nv else np.empty(0, out[0].dtype)), cpu, fe


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=14.0, help="paper-square seconds simulated (default 14)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dense-start", type=float, default=11.8,
                    help="the dense scenes' slice starts here (s; default 11.8: landmark 6 comes back from its "
                         "occlusion at 13.5 s)")
    ap.add_argument("--dense-duration", type=float, default=2.5, help="seconds per dense scene (default 2.5)")
    ap.add_argument("--rates", default="0.5,2,5,10,20", help="total scene rates, Mev/s (comma list)")
    ap.add_argument("--clutter", choices=("standin", "texture"), default="standin")
    ap.add_argument("--feedback", choices=("none", "truth"), default="none")
    ap.add_argument("--profile", action="store_true", help="cProfile the gated reference run")
    args = ap.parse_args()
    rates = [float(r) for r in args.rates.split(",") if r.strip()]
    with tempfile.TemporaryDirectory() as tmp:
        rec_dir = run_sim("paper-square", Path(tmp) / "rec", seed=args.seed, duration_s=args.duration, fmt="npz",
                          progress=False)
        rec = open_recording(rec_dir)
        rig = rec.rig
        ev_all = np.concatenate(list(rec.events(batch_events=1_000_000)))
        imu = rec.imu()
        truth = Truth(Path(rec_dir), rec)
        fb = truth if args.feedback == "truth" else None
        configs = (("gated", FrontEndConfig(roi_gating=True)), ("ungated", FrontEndConfig(roi_gating=False)))
        # warm-up: every kernel compiled (and cached) before anything is timed
        for _, cfg in configs:
            run_front_end(rig, ev_all[ev_all["t"] < ev_all["t"][0] + 0.5], imu, cfg, fb)
        print(f"one thread (NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}), events in memory, CPU time of "
              f"this process, compilation excluded; feedback: {args.feedback}; clutter: {args.clutter}")
        hdr = (f"{'scene':>22s} {'Mev/s in':>8s} {'mode':>8s} {'Mev/s':>7s} {'RT x':>6s} {'ident %':>7s} "
               f"{'wrong':>5s} {'cent px':>7s} {'entries':>7s} {'entry max/med ms':>16s} {'kept %':>6s} "
               f"{'full/gated/shed win':>19s}")
        print(hdr)

        def row(name, ev, t_lo, t_hi, profile=False):
            span = float(ev["t"][-1] - ev["t"][0])
            for mode, cfg in configs:
                nv, cpu, fe = run_front_end(rig, ev, imu, cfg, fb, profile=profile and mode == "gated")
                s = truth.score(nv, t_lo, t_hi)
                roi = fe.status["roi"]
                kept = 100.0 * roi["events_kept"] / max(roi["events_in"], 1)
                print(f"{name:>22s} {ev.shape[0] / span / 1e6:8.2f} {mode:>8s} {ev.shape[0] / cpu / 1e6:7.2f} "
                      f"{span / cpu:6.1f} {100 * s['identified']:7.2f} {s['wrong']:5d} {s['centroid_px']:7.3f} "
                      f"{s['entries']:7d} {s['entry_max_ms']:8.0f}/{s['entry_median_ms']:<7.0f} {kept:6.1f} "
                      f"{roi['full_frame_windows']:>7d}/{roi['gated_windows']}/{roi['shed_windows']}", flush=True)

        t0 = float(ev_all["t"][0])
        row(f"paper-square {args.duration:g} s", ev_all, t0 + 0.5, float(ev_all["t"][-1]) - 0.02, profile=args.profile)
        a, b = t0 + args.dense_start, t0 + args.dense_start + args.dense_duration
        base = ev_all[(ev_all["t"] >= a) & (ev_all["t"] < b)]
        base_rate = base.shape[0] / (b - a) / 1e6
        cam = rig.camera
        for r in rates:
            if args.clutter == "texture":
                try:
                    d = run_sim("paper-square", Path(tmp) / f"tex{r:g}", seed=args.seed, duration_s=b - t0, fmt="npz",
                                progress=False, texture_rate_mevs=max(r - base_rate, 0.0))
                except TypeError:
                    print("--clutter texture: this tree's simulator has no texture_rate_mevs (not merged yet)")
                    return 2
                e2 = np.concatenate(list(open_recording(d).events(batch_events=1_000_000)))
                ev = e2[(e2["t"] >= a) & (e2["t"] < b)]
            elif r > base_rate:
                ev = merge(base, standin_clutter(a, b, r - base_rate, cam.width, cam.height, args.seed + 1))
            else:
                ev = base
            row(f"dense {r:g} Mev/s", ev, a + 0.3, b - 0.02)
            del ev
    return 0


if __name__ == "__main__":
    sys.exit(main())
