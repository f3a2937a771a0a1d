"""The estimators on a driving rover, per ``--rover-model`` (issue 17): TDKF, fixed-lag and batch smoother.

    python bench/rover.py                                  # rover-drive 12 s, seeds 0 1 2, static and imu
    python bench/rover.py --seeds 0 --duration 6
    python bench/rover.py --true-rover-bias                # the rover IMU without its (true) initial biases
    python bench/rover.py --full --models static imu       # nvbm run's whole pipeline per model (slow)

Each seed's recording is simulated once (``nvbm sim rover-drive``, kept under ``--cache``). By
default the front end and the TDKF run once per seed with ``--rover-model imu``
(:func:`nvbm.runner.compute_run`; its NVBMs and TDKF estimates are kept under ``--cache``), and the
two smoothers then run on those NVBMs per model in ``--models`` (static, imu), fed as the runner
feeds them (an NVBM window at the first IMU sample at or after its end; the batch initialised from
the TDKF): the smoothers' figures of ``nvbm run --estimators tdkf,smoother,batch --rover-model imu``
and what the static model would make of the same NVBMs. ``--full`` runs the whole pipeline per
model instead (the static model's front end then gets the static TDKF's feedback, as ``nvbm run
--rover-model static`` does; ``constant-velocity`` needs it). The table gives, per model and
estimator, the worst axis's mean position error (after the metrics' 1 s of convergence) and its
largest error, mean over the seeds with the spread (min-max). ``--true-rover-bias`` subtracts the
simulator's initial rover IMU biases (``scenario.json``) from a copy of ``rover_imu.txt``: what
absorbing them in the UAV's bias states costs (``backend/smoother/relative.py``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ESTIMATORS = ("tdkf", "smoother", "batch")


def recording(cache: Path, scenario: str, seed: int, duration: float, true_bias: bool) -> Path:
    from nvbm.sim.generate import run_sim

    out = cache / f"{scenario}-{duration:g}s-seed{seed}"
    if not (out / "rig.toml").is_file():
        run_sim(scenario, out, seed=seed, duration_s=duration, progress=False)
    if not true_bias:
        return out
    nb = cache / f"{out.name}-nobias"
    if not (nb / "rig.toml").is_file():
        shutil.copytree(out, nb, dirs_exist_ok=True)
        bias = json.loads((out / "scenario.json").read_text())["rover"]["rover_imu_initial_bias"]
        data = np.loadtxt(out / "rover_imu.txt", ndmin=2)
        data[:, 1:4] -= np.asarray(bias["accel_mps2"])
        data[:, 4:7] -= np.asarray(bias["gyro_rad_s"])
        np.savetxt(nb / "rover_imu.txt", data, fmt="%.9f", header="t ax ay az gx gy gz")
    return nb


def _front_end_and_tdkf(rec: Path):
    """The front end's NVBMs and the TDKF's estimates of ``nvbm run --rover-model imu`` (cached)."""
    from nvbm.messages.events import ESTIMATE_DTYPE
    from nvbm.messages.formats import open_any
    from nvbm.runner import compute_run

    cache = rec / "bench_rover_imu_frontend.npz"
    if cache.is_file():
        z = np.load(cache)
        return z["nvbm"], z["tdkf"], json.loads(str(z["tdkf_metrics"]))
    run = compute_run(open_any(rec), estimators=("tdkf",), rover_model="imu")
    nvbm, _ = run.frontend_outputs()
    tdkf = run.estimates["tdkf"].astype(ESTIMATE_DTYPE)
    m = run.report.get("tdkf_metrics", {})
    np.savez(cache, nvbm=nvbm, tdkf=tdkf, tdkf_metrics=json.dumps(m))
    return nvbm, tdkf, m


def smoothers_on_tdkf_run(rec: Path, models):
    """``(model, estimator, mean mm, max mm)`` of the TDKF (imu) and of both smoothers per model on
    the imu run's NVBMs (module docstring)."""
    from nvbm.backend.rover import RoverMotion
    from nvbm.backend.smoother import BatchSmoother, FixedLagSmoother, SmootherConfig
    from nvbm.evaluation.metrics import pose_metrics
    from nvbm.messages.camera import undistort_pixels
    from nvbm.messages.events import estimates_to_poses
    from nvbm.messages.formats import open_any
    from nvbm.runner import _Estimators, _smoother_rows
    from nvbm.profiling import BlockTimer

    r = open_any(rec)
    rig = r.rig
    nv, tdkf, tm = _front_end_and_tdkf(rec)
    gt = r.groundtruth()
    t_first = r.duration_s()[0]
    out = [("imu", "tdkf", 1e3 * tm["position_mean_axis_m"], 1e3 * tm["position_max_axis_m"])]
    imu = r.imu()
    off = rig.camera_imu.time_offset_s
    t_imu = imu["t"] + off
    tw = np.unique(nv["t"])
    windows = []
    for t in tw:
        m = nv["t"] == t
        uv = undistort_pixels(rig.camera, np.stack([nv["u_px"][m], nv["v_px"][m]], -1))
        windows.append((float(t), nv["landmark_id"][m].astype(np.int64), uv))
    at = np.searchsorted(tw, t_imu + 1e-9, side="right")  # windows closed by each IMU sample
    for model in models:
        rover = (RoverMotion(r.rover_imu(), rig.rover_imu, gravity=rig.imu.gravity) if model == "imu" else None)
        cfg = SmootherConfig()
        sm, bt = FixedLagSmoother(rig, cfg, rover=rover), BatchSmoother(rig, cfg, rover=rover)
        rows, j = [], 0
        for k in range(imu.shape[0]):
            s = imu[k]
            a = np.array([s["ax"], s["ay"], s["az"]])
            w = np.array([s["gx"], s["gy"], s["gz"]])
            e = sm.add_imu(float(t_imu[k]), a, w)
            bt.add_imu(float(t_imu[k]), a, w)
            made = []
            for t, ids, uv in windows[j:at[k]]:
                kf = sm.add_nvbm(t, ids, uv)
                if kf is not None:
                    made.append(kf)
                bt.add_nvbm(t, ids, uv)
            j = max(j, int(at[k]))
            got = made if made else ([e] if e is not None else [])
            if got:
                rows.append(_smoother_rows(got))
        est = _Estimators(rig, (), BlockTimer())
        est.rows["tdkf"] = [tdkf]
        est.batch = bt
        for name, res in (("smoother", np.concatenate(rows)), ("batch", est.solve_batch())):
            m = pose_metrics(gt, estimates_to_poses(res), t_start_s=t_first)
            out.append((model, name, 1e3 * m["position_mean_axis_m"], 1e3 * m["position_max_axis_m"]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="rover-drive")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--models", nargs="+", default=["static", "imu"])
    ap.add_argument("--true-rover-bias", action="store_true", help="remove the rover IMU's true initial biases")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/nvbm-bench-rover"))
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("--full", action="store_true", help="the whole pipeline per model (slow)")
    args = ap.parse_args(argv)

    from nvbm.messages.formats import open_any
    from nvbm.runner import compute_run

    args.cache.mkdir(parents=True, exist_ok=True)
    rows: dict[tuple[str, str], list[tuple[float, float]]] = {}
    used: dict[tuple[str, str], set] = {}
    for seed in args.seeds:
        rec = recording(args.cache, args.scenario, seed, args.duration, args.true_rover_bias)
        if not args.full:
            for model, est, mean, mx in smoothers_on_tdkf_run(rec, args.models):
                rows.setdefault((model, est), []).append((mean, mx))
                used.setdefault((model, est), set()).add(model if est != "tdkf" else "imu")
                print(f"seed {seed} {model:9s} {est:8s} {mean:.3f} / {mx:.1f} mm", flush=True)
            continue
        for model in args.models:
            t0 = time.perf_counter()
            run = compute_run(open_any(rec), estimators=ESTIMATORS, rover_model=model)
            rep = run.report
            line = [f"seed {seed} {model:17s} ({time.perf_counter() - t0:5.0f} s):"]
            for est in ESTIMATORS:
                m = rep.get(f"{est}_metrics") or {}
                if not m.get("n"):
                    line.append(f"{est} -")
                    continue
                mean, mx = 1e3 * m["position_mean_axis_m"], 1e3 * m["position_max_axis_m"]
                rows.setdefault((model, est), []).append((mean, mx))
                used.setdefault((model, est), set()).add(rep["rover_model"].get(est))
                line.append(f"{est} {mean:.3f} / {mx:.1f} mm")
            print(" ".join(line), flush=True)

    print(f"\n{args.scenario} {args.duration:g} s, seeds {' '.join(map(str, args.seeds))}"
          f"{', rover IMU without its initial biases' if args.true_rover_bias else ''}: worst axis, mean over"
          " seeds (min-max)\n")
    print("| --rover-model | estimator (model it ran) | position mean | position max |")
    print("|---|---|---|---|")
    out = {}
    for (model, est), v in rows.items():
        a = np.array(v)
        ran = "/".join(sorted(str(u) for u in used[(model, est)]))
        print(f"| {model} | {est} ({ran}) | {a[:, 0].mean():.3f} mm ({a[:, 0].min():.3f}-{a[:, 0].max():.3f}) "
              f"| {a[:, 1].mean():.1f} mm ({a[:, 1].min():.1f}-{a[:, 1].max():.1f}) |")
        out[f"{model}/{est}"] = {"ran": ran, "mean_mm": a[:, 0].tolist(), "max_mm": a[:, 1].tolist()}
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
