"""PNG plots of an offline run, as a reader of the paper expects them (matplotlib, Agg backend).

They take arrays (estimates, the front end's NVBM and track rows, ground truth), not files: the
caller reads or keeps them, so the same plots serve the offline runner and a later calibration.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nvbm.messages.camera import undistort_pixels
from nvbm.messages.events import estimates_to_poses, pose_positions, pose_quats_xyzw
from nvbm.messages.rig import Rig

from .metrics import PoseInterpolator, true_projections

COLORS = {"truth": "k", "tdkf": "tab:blue", "smoother": "tab:orange", "batch": "tab:green"}
LABELS = {"truth": "ground truth", "tdkf": "TDKF", "smoother": "GTSAM fixed-lag", "batch": "GTSAM batch"}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def make_plots(out_dir: Path, *, rig: Rig, groundtruth: np.ndarray | None, report: dict,
               estimates: dict[str, np.ndarray], nvbms: np.ndarray, tracks: np.ndarray) -> dict[str, Path]:
    """Write the plots into ``out_dir``; returns name -> path of what was written.

    Args:
        rig: the recording's rig (landmarks, camera).
        groundtruth: ``POSE_DTYPE`` ``T_LB`` or None; the error plots need at least two poses.
        report: the run's report (its ``histogram_window`` gives the frequency histogram).
        estimates: estimator name (``tdkf``, ``smoother``, ``batch``) -> ``ESTIMATE_DTYPE`` rows.
        nvbms, tracks: the front end's ``NVBM_DTYPE`` and ``TRACK_DTYPE`` rows (raw and undistorted
            pixels), for the LTKF-against-centroids plot.
    """
    plt = _plt()
    out_dir = Path(out_dir)
    files: dict[str, Path] = {}
    gt = groundtruth
    interp = PoseInterpolator.from_poses(gt) if gt is not None and gt.shape[0] >= 2 else None
    poses = {k: estimates_to_poses(v) for k, v in estimates.items() if v.shape[0]}

    if poses:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
        for ax, (i, j, xl, yl) in zip(axes, ((0, 1, "x (m)", "y (m)"), (0, 2, "x (m)", "z (m)"))):
            if gt is not None:
                p = pose_positions(gt)
                ax.plot(p[:, i], p[:, j], color=COLORS["truth"], lw=2, label=LABELS["truth"])
            for k, ps in poses.items():
                p = pose_positions(ps)
                ax.plot(p[:, i], p[:, j], color=COLORS[k], lw=1, label=LABELS[k])
            ax.plot([0], [0], "r^", label="rover (L origin)")
            ax.set_xlabel(xl), ax.set_ylabel(yl), ax.axis("equal"), ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle("UAV trajectory relative to the rover (T_LB)")
        files["plot_trajectory"] = _save(fig, out_dir / "trajectory.png")

    if poses and interp is not None:
        from scipy.spatial.transform import Rotation

        fig_p, ax_p = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
        fig_o, ax_o = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
        for k, ps in poses.items():
            ps = ps[interp.covers(ps["t"])]
            if ps.shape[0] == 0:
                continue
            R_gt, p_gt = interp(ps["t"])
            e = (pose_positions(ps) - p_gt) * 1e3
            dR = Rotation.from_matrix(R_gt).inv() * Rotation.from_quat(pose_quats_xyzw(ps))
            eul = np.degrees(dR.as_euler("ZYX"))[:, ::-1]
            for a in range(3):
                ax_p[a].plot(ps["t"], e[:, a], color=COLORS[k], lw=0.8, label=LABELS[k])
                ax_o[a].plot(ps["t"], eul[:, a], color=COLORS[k], lw=0.8, label=LABELS[k])
        for a, n in enumerate("xyz"):
            ax_p[a].set_ylabel(f"{n} error (mm)"), ax_p[a].grid(alpha=0.3)
            ax_p[a].axhline(13.7, color="r", ls=":", lw=0.8), ax_p[a].axhline(-13.7, color="r", ls=":", lw=0.8)
        for a, n in enumerate(("roll", "pitch", "yaw")):
            ax_o[a].set_ylabel(f"{n} error (°)"), ax_o[a].grid(alpha=0.3)
        ax_p[0].legend(fontsize=8), ax_o[0].legend(fontsize=8)
        ax_p[2].set_xlabel("t (s)"), ax_o[2].set_xlabel("t (s)")
        fig_p.suptitle("Position error per axis (dotted: the paper's max 13.7 mm)")
        fig_o.suptitle("Orientation error per axis")
        files["plot_position_error"] = _save(fig_p, out_dir / "position_error.png")
        files["plot_orientation_error"] = _save(fig_o, out_dir / "orientation_error.png")

    h = report.get("histogram_window")
    if h and h.get("freqs_hz"):
        f = np.asarray(h["freqs_hz"])
        fig, ax = plt.subplots(figsize=(9, 4))
        ax.hist(f, bins=np.arange(100, max(1000, f.max() + 10), 5), density=True, color="0.7", label="transition frequencies")
        x = np.linspace(100, max(1000, f.max() + 10), 2000)
        fit = h["fit"]
        pdf = np.zeros_like(x)
        for mu, sd, w in zip(fit["means"], fit["stds"], fit["weights"]):
            sd = max(sd, 1e-3)
            pdf += w * np.exp(-0.5 * ((x - mu) / sd) ** 2) / (sd * np.sqrt(2 * np.pi))
        ax.plot(x, pdf, "tab:blue", label=f"GMM, J_opt = {len(fit['means'])} (BIC)")
        for lm in rig.landmarks:
            ax.axvline(lm.frequency_hz, color="tab:red", ls=":", lw=0.8)
        ax.set_xlabel("f (Hz)"), ax.set_ylabel("density"), ax.legend(fontsize=8)
        ax.set_title(f"One 10 ms window at t = {h['t_s']:.2f} s (dotted: rig frequencies)")
        files["plot_frequency_histogram"] = _save(fig, out_dir / "frequency_histogram.png")

    nv, tk = nvbms, tracks
    if nv.shape[0] and tk.shape[0]:
        ids, counts = np.unique(nv["landmark_id"], return_counts=True)
        lid = int(ids[np.argmax(counts)])
        n1, t1 = nv[nv["landmark_id"] == lid], tk[tk["landmark_id"] == lid]
        uv = undistort_pixels(rig.camera, np.stack([n1["u_px"], n1["v_px"]], -1))
        fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
        if interp is not None:
            k = list(rig.landmark_ids).index(lid)
            tt = t1["t"][interp.covers(t1["t"])]
            uvt, _ = true_projections(rig, interp, tt, distort=False)
            for a in range(2):
                ax[a].plot(tt, uvt[:, k, a], "k", lw=1.5, label="truth")
        for a, n in enumerate("uv"):
            ax[a].plot(n1["t"], uv[:, a], ".", ms=2.5, color="tab:gray", label="raw centroid (100 Hz)")
            ax[a].plot(t1["t"], t1[f"{n}_px"], color="tab:blue", lw=0.8, label="LTKF (200 Hz)")
            ax[a].set_ylabel(f"{n} (undistorted px)"), ax[a].grid(alpha=0.3)
        ax[0].legend(fontsize=8), ax[1].set_xlabel("t (s)")
        freq = rig.landmark(lid).frequency_hz
        fig.suptitle(f"LTKF vs raw centroids, landmark {lid} ({freq:g} Hz)")
        files["plot_ltkf"] = _save(fig, out_dir / "ltkf_vs_centroids.png")
    return files


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path
