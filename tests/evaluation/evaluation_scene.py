"""A synthetic scene for the evaluation tests: ground truth, and front-end outputs at the truth."""

from __future__ import annotations

import numpy as np

from nvbm.evaluation import PoseInterpolator, true_projections
from nvbm.messages.events import NVBM_DTYPE, TRACK_DTYPE, make_poses


def straight_line(t: np.ndarray) -> np.ndarray:
    """``T_LB`` of a UAV 5 m from the rover, moving at (0.2, 0.3, 0.1) m/s, level, facing it (+x)."""
    p = np.stack([-5.0 + 0.2 * t, 0.3 * t, 1.5 + 0.1 * t], axis=-1)
    return make_poses(t, p, np.tile([0.0, 0.0, 0.0, 1.0], (t.size, 1)))


def make_scene(rig):
    """``(rig, ground truth, NVBMs, tracks)``: 1.2 s of ground truth at 200 Hz; an NVBM per 10 ms
    window and a track row per 5 ms for every landmark, at its true pixel (``rig`` without
    distortion: raw = undistorted), each NVBM at its landmark's frequency + 1 Hz."""
    gt = straight_line(np.arange(0, 241) * 0.005)
    interp = PoseInterpolator.from_poses(gt)
    ids, freqs = rig.landmark_ids, rig.frequencies_hz

    def rows(dtype, t):
        uv, vis = true_projections(rig, interp, t)
        assert vis.all()  # every landmark in view all the time: the tests' counts rely on it
        out = np.zeros(t.size * ids.size, dtype)
        out["t"] = np.repeat(t, ids.size)
        out["landmark_id"] = np.tile(ids, t.size)
        out["u_px"], out["v_px"] = uv[..., 0].ravel(), uv[..., 1].ravel()
        return out

    nv = rows(NVBM_DTYPE, np.arange(1, 121) * 0.01)
    nv["window_s"] = 0.01
    nv["freq_hz"] = np.tile(freqs, 120) + 1.0
    nv["n_transitions"] = 50
    tk = rows(TRACK_DTYPE, np.arange(2, 241) * 0.005)
    return rig, gt, nv, tk
