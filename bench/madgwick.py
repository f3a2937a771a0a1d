"""Our Madgwick (``backend/madgwick.py``) against the maintained libraries ``imufusion`` and ``ahrs``.

Issue 4 item 2: choose by measured accuracy and speed. All filters get the same seeded IMU of the
simulated ``paper-square`` scenario and the same reference standing in for PnP, at 100 Hz
(every other 200 Hz IMU sample), from the ground truth interpolated to the IMU samples:

* run "yaw" (the paper, §IV-B): truth ZYX yaw + N(0, 0.1°);
* run "full": truth attitude rotated by N(0, 0.1°) per axis (in L).

Filters and how each takes the reference (L is treated as NWU: x "north", z up; the ZYX yaw of
``R_LB`` is then imufusion's heading; all quaternions are ``R_LB``, B to L):

* ours yaw  -- ``Madgwick(beta, yaw_gain)`` with BackEnd's gains, ``predict`` + ``update_yaw``;
* ours full -- the same + ``update_orientation(R, tilt_gain, tilt_bias_gain)`` before
  ``update_yaw``, as ``BackEnd`` with ``orientation="full"``;
* ours variants (diagnostic, not BackEnd's config): ``gyro_bias_gain`` (ζ) 0, i.e. no gravity-
  gradient bias learning (thrust accelerations corrupt it on a quadrotor), and for "full" also
  ``tilt_gain`` 0.1;
* imufusion -- ``Ahrs.update_external_heading(gyro deg/s, accel g, heading deg)`` at reference
  samples, ``update_no_magnetometer`` otherwise. Fusion has no attitude input; for "full" it is
  emulated at reference samples by ``Ahrs.update`` with a synthesised accelerometer
  ``R_ref^T e_z`` (the specific force of an unaccelerated body at the reference attitude) and
  magnetometer ``R_ref^T e_x``;
* ahrs       -- ``ahrs.filters.Madgwick.updateMARG`` at reference samples with a synthesised
  magnetometer, ``updateIMU`` otherwise. "yaw": ``m_B = R̂^T [cos(ψ̂-ψ_ref), sin(ψ̂-ψ_ref), 0]``,
  i.e. the field of a horizontal "north" seen at the filter's own tilt and the reference yaw,
  so the magnetic gradient corrects the heading only; "full": accelerometer and magnetometer
  synthesised from ``R_ref`` as for imufusion.

All filters start at the first reference attitude (imufusion with ``skip_startup``: no gain ramp,
no heading zeroing) and a zero gyro bias. Neither library estimates a gyro bias while moving.
The libraries run with their default gain and a small gain sweep (one gain serves gravity and
heading in both). Errors are ZYX roll/pitch/yaw differences to the truth after ``--skip`` s;
µs per update is one IMU sample (plus the reference correction when there is one), measured
around the filter call(s) with the inputs pre-converted to each library's units, except the
synthesised magnetometer of "ahrs yaw", which depends on the state and is timed with it.

    .venv/bin/python bench/madgwick.py [--seed 0] [--duration 20] [--skip 1]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

# the repo root before bench/ (the script's folder, where bench/backend.py would shadow the package)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nvbm.backend.madgwick import Madgwick  # noqa: E402
from nvbm.backend.pipeline import BackEndConfig  # noqa: E402
from nvbm.sim.generate import simulate  # noqa: E402

try:
    import imufusion
except ImportError:  # optional: the "bench" extra
    imufusion = None
try:
    from ahrs.filters import Madgwick as AhrsMadgwick
except ImportError:
    AhrsMadgwick = None

REF_NOISE_DEG = 0.1
REF_EVERY = 2  # IMU 200 Hz -> reference 100 Hz
FUSION_GAINS = (0.5, 0.1, 0.2, 1.0, 2.0)  # first is the library default
AHRS_GAINS = (0.041, 0.01, 0.02, 0.1, 0.3)  # first is ahrs' default MARG gain


@dataclass
class Case:
    """Inputs of every filter. N IMU samples; arrays are per sample."""

    dt: np.ndarray  # (N,) s, dt[0] unused
    gyro: np.ndarray  # (N, 3) rad/s in B
    accel: np.ndarray  # (N, 3) m/s² specific force in B
    gravity: float
    R_true: np.ndarray  # (N, 3, 3) R_LB at the IMU samples
    has_ref: np.ndarray  # (N,) bool
    yaw_ref: np.ndarray  # (N,) rad, truth yaw + noise (NaN where no reference)
    R_ref: np.ndarray  # (N, 3, 3) truth attitude with rotation noise


def make_case(seed: int, duration_s: float) -> Case:
    res = simulate("paper-square", seed=seed, duration_s=duration_s)
    imu, gt = res.imu, res.groundtruth
    t_cam = imu["t"] + res.rig.camera_imu.time_offset_s
    keep = (t_cam >= gt["t"][0]) & (t_cam <= gt["t"][-1])
    imu, t_cam = imu[keep], t_cam[keep]
    rot = Rotation.from_quat(np.stack([gt["qx"], gt["qy"], gt["qz"], gt["qw"]], axis=1))
    R_true = Slerp(gt["t"], rot)(t_cam).as_matrix()
    n = imu.shape[0]
    rng = np.random.default_rng(seed + 1000)
    sig = math.radians(REF_NOISE_DEG)
    has_ref = np.zeros(n, dtype=bool)
    has_ref[::REF_EVERY] = True
    yaw_true = np.arctan2(R_true[:, 1, 0], R_true[:, 0, 0])
    yaw_ref = np.where(has_ref, yaw_true + rng.normal(0.0, sig, n), np.nan)
    R_ref = Rotation.from_rotvec(rng.normal(0.0, sig, (n, 3))).as_matrix() @ R_true
    dt = np.diff(imu["t"], prepend=imu["t"][0])
    return Case(
        dt=dt,
        gyro=np.stack([imu["gx"], imu["gy"], imu["gz"]], axis=1),
        accel=np.stack([imu["ax"], imu["ay"], imu["az"]], axis=1),
        gravity=float(res.rig.imu.gravity),
        R_true=R_true,
        has_ref=has_ref,
        yaw_ref=yaw_ref,
        R_ref=R_ref,
    )


def _R_wxyz(q) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _wxyz_from_R(R: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


# ---------------------------------------------------------------------------------- filters
# each returns (R_est (N, 3, 3), ns per update (N - 1,))


def run_ours(case: Case, mode: str, tilt_gain: float | None = None, **madgwick_kw) -> tuple[np.ndarray, np.ndarray]:
    """BackEnd's gains (``BackEndConfig``) unless overridden (variants: ``gyro_bias_gain``, ``tilt_gain``)."""
    c = BackEndConfig()
    tilt_gain = c.tilt_gain if tilt_gain is None else tilt_gain
    kw = dict(beta=c.madgwick_beta, yaw_gain=c.yaw_gain) | madgwick_kw
    m = Madgwick(**kw, q0_xyzw=Rotation.from_matrix(case.R_ref[0]).as_quat())
    yaw_of_ref = np.arctan2(case.R_ref[:, 1, 0], case.R_ref[:, 0, 0])
    n = case.dt.shape[0]
    out, ns = np.empty((n, 3, 3)), np.empty(n - 1, dtype=np.int64)
    out[0] = m.R_LB
    gyro, accel, dt = list(case.gyro), list(case.accel), case.dt.tolist()
    pc = time.perf_counter_ns
    for i in range(1, n):
        if mode == "yaw":
            t0 = pc()
            m.predict(dt[i], gyro[i], accel[i])
            if case.has_ref[i]:
                m.update_yaw(case.yaw_ref[i])
            ns[i - 1] = pc() - t0
        else:
            R = case.R_ref[i]
            t0 = pc()
            m.predict(dt[i], gyro[i], accel[i])
            if case.has_ref[i]:
                m.update_orientation(R, tilt_gain, c.tilt_bias_gain)
                m.update_yaw(yaw_of_ref[i])
            ns[i - 1] = pc() - t0
        out[i] = m.R_LB
    return out, ns


def run_fusion(case: Case, mode: str, gain: float) -> tuple[np.ndarray, np.ndarray]:
    a = imufusion.Ahrs()
    rate = 1.0 / float(np.median(case.dt[1:]))
    a.set_settings(imufusion.AhrsSettings(sample_rate=rate, convention=imufusion.CONVENTION_NWU, gain=gain))
    a.skip_startup()
    a.set_quaternion(_wxyz_from_R(case.R_ref[0]))
    n = case.dt.shape[0]
    gyro = list(np.degrees(case.gyro))
    acc = list(case.accel / case.gravity)
    heading = np.degrees(case.yaw_ref).tolist()
    acc_ref = list(np.ascontiguousarray(case.R_ref[:, 2, :]))  # R^T e_z
    mag_ref = list(np.ascontiguousarray(case.R_ref[:, 0, :]))  # R^T e_x
    out, ns = np.empty((n, 3, 3)), np.empty(n - 1, dtype=np.int64)
    out[0] = _R_wxyz(a.get_quaternion())
    pc = time.perf_counter_ns
    for i in range(1, n):
        if case.has_ref[i] and mode == "yaw":
            t0 = pc()
            a.update_external_heading(gyro[i], acc[i], heading[i])
        elif case.has_ref[i]:
            t0 = pc()
            a.update(gyro[i], acc_ref[i], mag_ref[i])
        else:
            t0 = pc()
            a.update_no_magnetometer(gyro[i], acc[i])
        ns[i - 1] = pc() - t0
        out[i] = _R_wxyz(a.get_quaternion())
    return out, ns


def _mag_from_yaw(q: np.ndarray, yaw_ref: float) -> np.ndarray:
    """Horizontal unit field along L x, in B, at the filter's own tilt and the reference yaw."""
    R = _R_wxyz(q)
    d = math.atan2(R[1, 0], R[0, 0]) - yaw_ref
    return R.T @ np.array([math.cos(d), math.sin(d), 0.0])


def run_ahrs(case: Case, mode: str, gain: float) -> tuple[np.ndarray, np.ndarray]:
    f = AhrsMadgwick(frequency=1.0 / float(np.median(case.dt[1:])), gain=gain)
    q = _wxyz_from_R(case.R_ref[0])
    n = case.dt.shape[0]
    gyro, acc, dt = list(case.gyro), list(case.accel), case.dt.tolist()
    acc_ref = list(np.ascontiguousarray(case.R_ref[:, 2, :]))
    mag_ref = list(np.ascontiguousarray(case.R_ref[:, 0, :]))
    out, ns = np.empty((n, 3, 3)), np.empty(n - 1, dtype=np.int64)
    out[0] = _R_wxyz(q)
    pc = time.perf_counter_ns
    for i in range(1, n):
        if case.has_ref[i] and mode == "yaw":
            t0 = pc()
            q = f.updateMARG(q, gyro[i], acc[i], _mag_from_yaw(q, case.yaw_ref[i]), dt=dt[i])
        elif case.has_ref[i]:
            t0 = pc()
            q = f.updateMARG(q, gyro[i], acc_ref[i], mag_ref[i], dt=dt[i])
        else:
            t0 = pc()
            q = f.updateIMU(q, gyro[i], acc[i], dt=dt[i])
        ns[i - 1] = pc() - t0
        out[i] = _R_wxyz(q)
    return out, ns


# ---------------------------------------------------------------------------------- metrics


@dataclass
class Row:
    name: str
    err_mean: np.ndarray  # (3,) deg roll, pitch, yaw
    err_max: np.ndarray  # (3,) deg
    us_mean: float
    us_p99: float

    @property
    def score(self) -> float:
        """Sum of the mean roll, pitch and yaw errors, deg (what "best" means below)."""
        return float(self.err_mean.sum())


def rpy_errors_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """(N, 3) |roll|, |pitch|, |yaw| differences (ZYX Euler, wrapped), deg."""
    e = Rotation.from_matrix(R_est).as_euler("ZYX")[:, ::-1] - Rotation.from_matrix(R_true).as_euler("ZYX")[:, ::-1]
    return np.degrees(np.abs((e + np.pi) % (2 * np.pi) - np.pi))


def evaluate(name: str, case: Case, result, skip_s: float) -> Row:
    R_est, ns = result
    t = np.cumsum(case.dt)
    sel = t >= t[0] + skip_s
    e = rpy_errors_deg(R_est[sel], case.R_true[sel])
    us = ns / 1e3
    return Row(name, e.mean(axis=0), e.max(axis=0), float(us.mean()), float(np.percentile(us, 99)))


def print_rows(rows: list[Row], ours: Row) -> None:
    print(f"{'filter':<26}{'roll mean/max':>15}{'pitch mean/max':>16}{'yaw mean/max':>15}{'us mean/p99':>14}{'err x':>7}{'time x':>8}")
    for r in rows:
        cols = "".join(f"{m:>7.3f}/{x:<7.3f}" for m, x in zip(r.err_mean, r.err_max))
        print(f"{r.name:<26}{cols} {r.us_mean:>6.1f}/{r.us_p99:<6.1f}{r.score / ours.score:>6.2f}{r.us_mean / ours.us_mean:>8.2f}")


def run_mode(case: Case, mode: str, skip_s: float) -> tuple[Row, list[Row]]:
    ours = evaluate(f"ours {mode}", case, run_ours(case, mode), skip_s)
    rows = [ours, evaluate("  variant: zeta=0", case, run_ours(case, mode, gyro_bias_gain=0.0), skip_s)]
    if mode == "full":
        rows.append(evaluate("  variant: zeta=0 tilt 0.1", case, run_ours(case, mode, 0.1, gyro_bias_gain=0.0), skip_s))
    if imufusion is not None:
        rows += [evaluate(f"imufusion gain {g:g}{' (def)' if k == 0 else ''}", case, run_fusion(case, mode, g), skip_s)
                 for k, g in enumerate(FUSION_GAINS)]
    if AhrsMadgwick is not None:
        rows += [evaluate(f"ahrs gain {g:g}{' (def)' if k == 0 else ''}", case, run_ahrs(case, mode, g), skip_s)
                 for k, g in enumerate(AHRS_GAINS)]
    return ours, rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds")
    ap.add_argument("--skip", type=float, default=1.0, help="seconds left out of the error statistics")
    args = ap.parse_args(argv)
    missing = [n for n, m in (("imufusion", imufusion), ("ahrs", AhrsMadgwick)) if m is None]
    if missing:
        print(f"not installed (skipped): {', '.join(missing)}")
    case = make_case(args.seed, args.duration)
    n_ref = int(case.has_ref.sum())
    print(f"paper-square seed {args.seed}: {case.dt.shape[0]} IMU samples, {n_ref} references "
          f"({REF_NOISE_DEG}° noise); errors in deg after {args.skip:g} s; 'err x' = sum of mean errors / ours, "
          f"'time x' = mean µs / ours")
    verdicts = []
    for mode, title in (("yaw", "reference: yaw only (paper)"), ("full", "reference: full attitude (tilt correction)")):
        print(f"\n== {title}")
        ours, rows = run_mode(case, mode, args.skip)
        print_rows(rows, ours)
        libs = [r for r in rows if not r.name.startswith(("ours", "  variant"))]
        if libs:
            acc = min(libs, key=lambda r: r.score)
            fast = min(libs, key=lambda r: r.us_mean)
            better = "library" if acc.score < ours.score else "ours"
            verdicts.append(f"{mode}: accuracy -> {better} (best library {acc.name}: {acc.score:.3f}° vs ours "
                            f"{ours.score:.3f}°, sum of mean r/p/y errors), speed -> "
                            f"{'library' if fast.us_mean < ours.us_mean else 'ours'} ({fast.name}: "
                            f"{fast.us_mean:.1f} µs vs ours {ours.us_mean:.1f} µs)")
    if verdicts:
        print("\nconclusion: " + "; ".join(verdicts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
