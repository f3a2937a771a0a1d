"""Errors of front-end outputs against ground truth (numpy only; no files, no plots).

Ground truth is ``T_LB`` (camera clock). The true projection of landmark ``j`` at time ``t`` is
``p_C = R_CB R_LB(t)^T (X_j - p_LB(t)) + t_CB`` through the rig camera (raw pixels with its
distortion; undistorted pixels without).
"""

from __future__ import annotations

import logging
import zipfile
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from nvbm.messages.camera import in_image, project_camera_points
from nvbm.messages.events import pose_positions, pose_quats_xyzw
from nvbm.messages.rig import Rig

log = logging.getLogger(__name__)

#: Windows projected at once for the identification rate (bounds memory on long recordings).
_WINDOW_CHUNK = 100_000


@dataclass
class PoseInterpolator:
    """Linear position / slerp orientation interpolation of a ``POSE_DTYPE`` trajectory."""

    t: np.ndarray
    p: np.ndarray
    slerp: Slerp

    @classmethod
    def from_poses(cls, poses: np.ndarray) -> "PoseInterpolator":
        if poses.shape[0] < 2:
            raise ValueError("PoseInterpolator needs at least two poses")
        return cls(poses["t"].copy(), pose_positions(poses), Slerp(poses["t"], Rotation.from_quat(pose_quats_xyzw(poses))))

    def covers(self, t: np.ndarray) -> np.ndarray:
        return (t >= self.t[0]) & (t <= self.t[-1])

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) times inside the trajectory -> (N, 3, 3) R_LB and (N, 3) p_LB."""
        t = np.clip(np.asarray(t, dtype=np.float64), self.t[0], self.t[-1])
        p = np.stack([np.interp(t, self.t, self.p[:, i]) for i in range(3)], axis=-1)
        return self.slerp(t).as_matrix(), p


def true_projections(rig: Rig, interp: PoseInterpolator, t: np.ndarray, *, distort: bool = True,
                     margin_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """True pixels of every rig landmark at times ``t``.

    Returns (N, M, 2) pixels (raw with ``distort``; undistorted without) and (N, M) visibility
    (in front of the camera and inside the sensor shrunk by ``margin_px``), M in the rig's order.
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    R_LB, p_LB = interp(t)
    R_CB, t_CB = rig.camera_imu.R_CB, rig.camera_imu.t_CB
    X = rig.landmark_positions  # (M, 3)
    d = X[None, :, :] - p_LB[:, None, :]  # (N, M, 3) in L
    p_B = np.einsum("nji,nmj->nmi", R_LB, d)  # R_LB^T d
    p_C = p_B @ R_CB.T + t_CB
    uv = project_camera_points(rig.camera, p_C.reshape(-1, 3), distort=distort).reshape(t.size, X.shape[0], 2)
    vis = (p_C[..., 2] > 0.05) & in_image(rig.camera, uv.reshape(-1, 2), margin_px).reshape(t.size, X.shape[0])
    return uv, vis


@dataclass
class PixelTruth:
    """True undistorted pixels of the landmarks at a high rate (the simulator's ``truth_projections.npz``).

    Ground truth at 200 Hz, interpolated, misses motor vibration (20-60 Hz, about a pixel) between
    its samples; the 200 Hz tracks sit between them (the 10 ms centroids do not), so with this
    reference the tracks are scored against what really happened.
    """

    t: np.ndarray  # (T,) s, camera clock
    landmark_ids: np.ndarray  # (M,)
    u: np.ndarray  # (T, M) undistorted px
    v: np.ndarray

    @classmethod
    def load(cls, path) -> "PixelTruth":
        """Read ``truth_projections.npz``; OSError, or ValueError/KeyError naming what is wrong."""
        try:
            with np.load(path) as z:
                t, ids, u, v = (np.asarray(z[k]) for k in ("t", "landmark_ids", "u_ideal", "v_ideal"))
        except (zipfile.BadZipFile, EOFError) as exc:
            raise ValueError(f"{path}: not a readable .npz ({exc})") from None
        if t.ndim != 1 or ids.ndim != 1 or u.shape != (t.size, ids.size) or v.shape != u.shape:
            raise ValueError(f"{path}: shapes t {t.shape}, landmark_ids {ids.shape}, u_ideal {u.shape}, v_ideal "
                             f"{v.shape}; expected (T,), (M,), (T, M), (T, M)")
        return cls(t, ids, u, v)

    def covers(self, landmark_ids) -> bool:
        """True when every one of ``landmark_ids`` has a column."""
        return set(int(i) for i in landmark_ids) <= set(int(i) for i in self.landmark_ids)

    def at(self, t: np.ndarray, landmark_ids: np.ndarray) -> np.ndarray:
        """(N, 2) true undistorted pixels of ``landmark_ids[i]`` at ``t[i]``."""
        col = {int(i): k for k, i in enumerate(self.landmark_ids)}
        k = np.array([col[int(i)] for i in landmark_ids], dtype=int)
        out = np.empty((t.shape[0], 2))
        for j in np.unique(k):
            m = k == j
            out[m, 0] = np.interp(t[m], self.t, self.u[:, j])
            out[m, 1] = np.interp(t[m], self.t, self.v[:, j])
        return out


def frontend_metrics(rig: Rig, groundtruth: np.ndarray, nvbms: np.ndarray, tracks: np.ndarray | None = None,
                     *, n_windows: int | None = None, window_s: float = 0.01, t_range: tuple[float, float] | None = None,
                     wrong_px: float = 5.0, visible_margin_px: float = 3.0, pixel_truth: PixelTruth | None = None) -> dict:
    """Identification, frequency, centroid and LTKF errors against ground truth.

    A window's NVBM is *wrong* when its centroid lies more than ``wrong_px`` from its landmark's
    true projection (``mislabelled`` when it lies within ``wrong_px`` of another landmark's).
    The identification rate counts (window, landmark in view) pairs, a landmark being in view when
    its true projection is at least ``visible_margin_px`` inside the sensor at the window's end.
    Track errors use ``pixel_truth`` when given and it has every rig landmark; otherwise (a
    ``--rig`` other than the simulator's) the interpolated ground truth, with a warning: the
    run's other results stand, so an auxiliary file must not fail it (``track_reference`` says
    which was used).
    """
    interp = PoseInterpolator.from_poses(groundtruth)
    ids = rig.landmark_ids
    col = {int(i): k for k, i in enumerate(ids)}
    freqs = rig.frequencies_hz
    out: dict = {"n_nvbm": int(nvbms.shape[0])}
    nv = nvbms[interp.covers(nvbms["t"])]
    if nv.shape[0]:
        k = np.array([col[int(i)] for i in nv["landmark_id"]])
        uv_true, _ = true_projections(rig, interp, nv["t"])
        own = uv_true[np.arange(nv.shape[0]), k]
        err = np.linalg.norm(np.stack([nv["u_px"], nv["v_px"]], -1) - own, axis=-1)
        dist_all = np.linalg.norm(np.stack([nv["u_px"], nv["v_px"]], -1)[:, None, :] - uv_true, axis=-1)
        dist_all[np.arange(nv.shape[0]), k] = np.inf
        wrong = ~(err <= wrong_px)
        mislabelled = wrong & (np.nanmin(dist_all, axis=1) <= wrong_px)
        ok = ~wrong
        ferr = np.abs(nv["freq_hz"] - freqs[k])
        out.update(
            wrong_identifications=int(wrong.sum()),
            mislabelled=int(mislabelled.sum()),
            freq_error_max_hz=float(ferr.max()),
            freq_error_mean_hz=float(ferr.mean()),
            centroid_error_mean_px=float(err[ok].mean()) if ok.any() else float("nan"),
            centroid_error_p95_px=float(np.percentile(err[ok], 95)) if ok.any() else float("nan"),
            per_landmark={
                int(i): {
                    "nvbm": int((nv["landmark_id"] == i).sum()),
                    "freq_mean_hz": float(nv["freq_hz"][nv["landmark_id"] == i].mean()) if (nv["landmark_id"] == i).any() else None,
                    "freq_error_max_hz": float(ferr[nv["landmark_id"] == i].max()) if (nv["landmark_id"] == i).any() else None,
                }
                for i in ids
            },
        )
    # identification rate over (window, landmark in view)
    if t_range is None and nv.shape[0]:
        t_range = (float(nv["t"].min()), float(nv["t"].max()))
    if t_range is not None:
        # only windows inside the ground truth are scored: clip first (a stray late time must not
        # make the window grid huge)
        lo, hi = max(t_range[0], interp.t[0]), min(t_range[1], interp.t[-1])
        t_end = np.arange(np.ceil(lo / window_s - 1e-6), np.floor(hi / window_s + 1e-6) + 1) * window_s if lo <= hi else np.empty(0)
        t_end = t_end[interp.covers(t_end)]
        vis = np.concatenate(
            [true_projections(rig, interp, t_end[s : s + _WINDOW_CHUNK], margin_px=visible_margin_px)[1]
             for s in range(0, t_end.size, _WINDOW_CHUNK)]
        ) if t_end.size else np.zeros((0, ids.size), bool)
        got = np.zeros_like(vis)
        wi = np.rint(nv["t"] / window_s).astype(np.int64) - np.rint(t_end[0] / window_s).astype(np.int64) if t_end.size else np.empty(0, int)
        if t_end.size and nv.shape[0]:
            sel = (wi >= 0) & (wi < t_end.size)
            good = ~wrong if "wrong_identifications" in out else np.ones(nv.shape[0], bool)
            sel &= good
            got[wi[sel], np.array([col[int(i)] for i in nv["landmark_id"][sel]], dtype=int)] = True
        n_pairs = int(vis.sum())
        out.update(
            windows=int(t_end.size),
            visible_pairs=n_pairs,
            identified_pairs=int((got & vis).sum()),
            identification_rate=float((got & vis).sum() / n_pairs) if n_pairs else float("nan"),
        )
    if tracks is not None and tracks.shape[0]:
        tk = tracks[interp.covers(tracks["t"])]
        if tk.shape[0]:
            if pixel_truth is not None and not pixel_truth.covers(ids):
                missing = sorted(set(int(i) for i in ids) - set(int(i) for i in pixel_truth.landmark_ids))
                log.warning("the pixel truth has no landmark %s of the rig (another rig than the simulator's?): "
                            "scoring the tracks against the interpolated ground truth",
                            ", ".join(map(str, missing)))
                pixel_truth = None
            if pixel_truth is not None:
                ok_t = (tk["t"] >= pixel_truth.t[0]) & (tk["t"] <= pixel_truth.t[-1])
                tk = tk[ok_t]
                ref = pixel_truth.at(tk["t"], tk["landmark_id"])
                out["track_reference"] = "pixel truth (truth_projections.npz)"
            else:
                kk = np.array([col[int(i)] for i in tk["landmark_id"]])
                uv_true_u, _ = true_projections(rig, interp, tk["t"], distort=False)
                ref = uv_true_u[np.arange(tk.shape[0]), kk]
                out["track_reference"] = "ground truth poses, interpolated"
            e = np.linalg.norm(np.stack([tk["u_px"], tk["v_px"]], -1) - ref, axis=-1)
            good = e < 50.0  # a track that jumped to clutter is counted apart, not averaged in
            out.update(track_error_mean_px=float(e[good].mean()) if good.any() else float("nan"),
                       track_error_p95_px=float(np.percentile(e[good], 95)) if good.any() else float("nan"),
                       track_outliers=int((~good).sum()))
    return out


def pose_metrics(groundtruth: np.ndarray, estimate: np.ndarray, *, t_start_s: float | None = None,
                 convergence_s: float = 1.0) -> dict:
    """Position and orientation errors of a ``POSE_DTYPE`` estimate against ground truth.

    Errors are taken at the estimate's times inside the ground truth, after ``convergence_s``
    from ``t_start_s`` (default: the estimate's first time). Position: per axis mean/max of
    ``|p_est - p_gt|`` and RMSE (metres), and the error as a percentage of the range ``|p_gt|``
    (rover origin to UAV). Orientation: per axis (roll, pitch, yaw of ``R_gt^T R_est``, ZYX)
    mean/max of the absolute angle, and the total rotation angle, degrees.
    """
    interp = PoseInterpolator.from_poses(groundtruth)
    if estimate.shape[0] == 0:
        return {"n": 0}
    t0 = float(estimate["t"][0]) if t_start_s is None else t_start_s
    est = estimate[interp.covers(estimate["t"]) & (estimate["t"] >= t0 + convergence_s)]
    if est.shape[0] == 0:
        return {"n": 0}
    R_gt, p_gt = interp(est["t"])
    p = pose_positions(est)
    e = p - p_gt
    ae = np.abs(e)
    rng = np.linalg.norm(p_gt, axis=1)
    R_est = Rotation.from_quat(pose_quats_xyzw(est))
    dR = Rotation.from_matrix(R_gt).inv() * R_est
    eul = np.degrees(np.abs(dR.as_euler("ZYX")))[:, ::-1]  # roll, pitch, yaw
    ang = np.degrees(dR.magnitude())
    finite = np.all(np.isfinite(p), axis=1)
    return {
        "n": int(est.shape[0]),
        "t_from_s": float(est["t"][0]),
        "position_mean_m": ae.mean(axis=0).tolist(),
        "position_max_m": ae.max(axis=0).tolist(),
        "position_rmse_m": np.sqrt((e**2).mean(axis=0)).tolist(),
        "position_mean_axis_m": float(ae.mean(axis=0).max()),
        "position_max_axis_m": float(ae.max()),
        "position_error_norm_mean_m": float(np.linalg.norm(e, axis=1).mean()),
        "range_m": [float(rng.min()), float(rng.max())],
        "position_pct_of_range_mean": float(100.0 * (np.linalg.norm(e, axis=1) / rng).mean()),
        "position_pct_of_range_max": float(100.0 * (np.linalg.norm(e, axis=1) / rng).max()),
        "orientation_mean_deg": eul.mean(axis=0).tolist(),
        "orientation_max_deg": eul.max(axis=0).tolist(),
        "orientation_mean_axis_deg": float(eul.mean(axis=0).max()),
        "orientation_max_axis_deg": float(eul.max()),
        "orientation_angle_mean_deg": float(ang.mean()),
        "orientation_angle_max_deg": float(ang.max()),
        "all_finite": bool(finite.all()),
    }
