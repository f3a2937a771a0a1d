"""Accuracy of the smoothers with and without online calibration on simulated recordings.

Runs the offline pipeline (``nvbm.runner.compute_run``: front end, TDKF, fixed-lag smoother,
batch) on each recording with the rig given (default: the recording's ``rig.toml``) under
``SmootherConfig(calibration=...)`` for each ``--calibration`` mode, and prints one JSON line per
(recording, mode): per estimator the mean per-axis position error (mm), the mean error as % of
range, the max; the fixed-lag smoother's update p50/p99 (ms, wall clock of this host) and its final
calibration against ``rig_true.toml`` when there is one.

    .venv/bin/python bench/smoother_calibration.py REC [REC ...] [--rig RIG] [--calibration fixed,online]
        [--estimators tdkf,smoother,batch]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np


def _errors(cal, true) -> dict:
    """The calibration's errors against the true rig (same conventions as the issue's figures)."""
    if true is None:
        return {}
    from scipy.spatial.transform import Rotation

    c, t = cal.camera, true.camera
    order = np.argsort(true.landmark_ids)
    dR = Rotation.from_matrix(np.asarray(cal.R_CB) @ np.asarray(true.camera_imu.R_CB).T).magnitude()
    g = np.asarray(true.imu.gravity_direction_L, dtype=float)
    return {
        "focal_pct": 100.0 * (c.fx / t.fx - 1.0),
        "principal_px": [c.cx - t.cx, c.cy - t.cy],
        "R_CB_deg": math.degrees(dR),
        "t_CB_mm": (1e3 * (np.asarray(cal.t_CB) - true.camera_imu.t_CB)).tolist(),
        "clock_ms": 1e3 * (cal.time_offset_s - true.camera_imu.time_offset_s),
        "landmarks_mm": float(1e3 * np.abs(cal.landmark_positions - true.landmark_positions[order]).mean()),
        "gravity_deg": math.degrees(math.acos(float(np.clip(np.dot(cal.gravity_direction_L, g), -1.0, 1.0)))),
        "version": int(cal.version),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="+")
    ap.add_argument("--rig", default=None, help="rig file (default: each recording's rig.toml)")
    ap.add_argument("--calibration", default="fixed,online")
    ap.add_argument("--estimators", default="tdkf,smoother,batch")
    args = ap.parse_args(argv)

    from nvbm.backend.smoother import SmootherConfig
    from nvbm.messages.recording import open_recording
    from nvbm.messages.rig import load_rig
    from nvbm.runner import _Estimators, compute_run

    est_names = tuple(args.estimators.split(","))
    for rec_path in args.recordings:
        true_file = Path(rec_path) / "rig_true.toml"
        true = load_rig(true_file) if true_file.is_file() else None
        for mode in args.calibration.split(","):
            rec = open_recording(rec_path, rig=args.rig)
            seen = {}
            orig_init = _Estimators.__init__

            def init(self, *a, **k):  # keep a handle on the fixed-lag smoother for its calibration
                orig_init(self, *a, **k)
                seen["est"] = self

            _Estimators.__init__ = init
            try:
                run = compute_run(rec, estimators=est_names, smoother_config=SmootherConfig(calibration=mode))
            finally:
                _Estimators.__init__ = orig_init
            row = {"recording": rec_path, "calibration": mode}
            for name in ("tdkf", "smoother", "batch"):
                m = run.report.get(f"{name}_metrics")
                if m and m.get("n"):
                    row[name] = {
                        "mean_axis_mm": round(1e3 * m["position_mean_axis_m"], 3),
                        "pct_of_range": round(m["position_pct_of_range_mean"], 4),
                        "max_axis_mm": round(1e3 * m["position_max_axis_m"], 2),
                        "range_m": [round(x, 2) for x in m["range_m"]],
                    }
            sm = seen["est"].smoother
            if sm is not None:
                ms = np.asarray(sm.stats["update_ms"])
                row["smoother_update_ms"] = {"p50": round(float(np.median(ms)), 2), "p99": round(float(np.percentile(ms, 99)), 2)}
                row["smoother_calibration"] = _errors(sm.calibration(), true)
            b = seen["est"].batch
            if b is not None and true is not None:
                g = np.asarray(true.imu.gravity_direction_L, dtype=float)
                row["batch_gravity_deg"] = math.degrees(math.acos(float(np.clip(np.dot(b.gravity_direction_L, g), -1, 1))))
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
