"""Accuracy of the smoothers with and without online calibration on simulated recordings.

Runs the offline pipeline (``nvbm.runner.compute_run``: front end and TDKF) once per recording
with the rig given (default: the recording's ``rig.toml``), keeps what the front end gave the
back ends at every IMU sample, and replays that through the fixed-lag smoother (and the batch,
``--batch``) for each ``--calibration`` mode, exactly as ``compute_run`` feeds them (its
``_Estimators.step``): the same NVBMs for every mode. Prints one JSON line per (recording, mode):
per estimator the mean per-axis position error (mm), the mean error as % of range, the max; the
fixed-lag smoother's update p50/p99 (ms, wall clock of this host) and its final calibration
against ``rig_true.toml`` when there is one.

    .venv/bin/python bench/smoother_calibration.py REC [REC ...] [--rig RIG] [--calibration fixed,online] [--batch]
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


def _metrics(m) -> dict | None:
    if not m or not m.get("n"):
        return None
    return {
        "mean_axis_mm": round(1e3 * m["position_mean_axis_m"], 3),
        "pct_of_range": round(m["position_pct_of_range_mean"], 4),
        "max_axis_mm": round(1e3 * m["position_max_axis_m"], 2),
        "range_m": [round(x, 2) for x in m["range_m"]],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="+")
    ap.add_argument("--rig", default=None, help="rig file (default: each recording's rig.toml)")
    ap.add_argument("--calibration", default="fixed,online")
    ap.add_argument("--batch", action="store_true", help="the batch smoother too")
    args = ap.parse_args(argv)

    from nvbm.backend.smoother import SmootherConfig
    from nvbm.evaluation.metrics import pose_metrics
    from nvbm.messages.events import estimates_to_poses
    from nvbm.messages.recording import open_recording
    from nvbm.messages.rig import load_rig
    from nvbm.profiling import BlockTimer
    from nvbm.runner import _Estimators, compute_run

    for rec_path in args.recordings:
        true_file = Path(rec_path) / "rig_true.toml"
        true = load_rig(true_file) if true_file.is_file() else None
        rec = open_recording(rec_path, rig=args.rig)
        steps = []
        orig_step = _Estimators.step

        def step(self, sample, fe_out):  # what the front end gives the back ends, per IMU sample
            steps.append((sample.copy(), fe_out))
            return orig_step(self, sample, fe_out)

        _Estimators.step = step
        try:
            run = compute_run(rec, estimators=("tdkf",))
        finally:
            _Estimators.step = orig_step
        gt = rec.groundtruth()
        t_first = rec.duration_s()[0]
        tdkf = _metrics(run.report.get("tdkf_metrics"))
        for mode in args.calibration.split(","):
            names = ("smoother", "batch") if args.batch else ("smoother",)
            est = _Estimators(rec.rig, names, BlockTimer(), None, SmootherConfig(calibration=mode))
            for sample, fe_out in steps:
                est.step(sample, fe_out)
            row = {"recording": rec_path, "rig": str(args.rig or "rig.toml"), "calibration": mode, "tdkf": tdkf,
                   "smoother": _metrics(pose_metrics(gt, estimates_to_poses(est.estimates("smoother")), t_start_s=t_first))}
            sm = est.smoother
            ms = np.asarray(sm.stats["update_ms"])
            row["smoother_update_ms"] = {"p50": round(float(np.median(ms)), 2), "p99": round(float(np.percentile(ms, 99)), 2)}
            row["smoother_calibration"] = _errors(sm.calibration(), true)
            if args.batch:
                rows = est.solve_batch()
                row["batch"] = _metrics(pose_metrics(gt, estimates_to_poses(rows), t_start_s=t_first))
                row["batch_calibration"] = _errors(est.batch.calibration(), true)
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
