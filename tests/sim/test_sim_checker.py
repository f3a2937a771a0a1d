"""Checker: per-window PnP on the simulated events reproduces the ground-truth camera pose.

Per 10 ms window, the centroid of each LED's events (ids from the simulator's per-event source,
positions and timestamps from the stream), undistorted, into OpenCV SQPnP; the camera position in L
is compared with the ground truth ``T_LB`` converted through ``R_CB``/``t_CB``.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from nvbm.messages.camera import undistort_pixels
from nvbm.sim.generate import simulate

WINDOW_S = 0.01


def _pnp_errors(res, t_from, t_to, min_events=20, undistort=True):
    ev, src = res.all_events()
    keep = (ev["t"] >= t_from) & (ev["t"] < t_to)
    ev, src = ev[keep], src[keep]
    rig = res.rig
    cam = rig.camera
    K = cam.K
    P = {lm.id: lm.position for lm in rig.landmarks}
    R_CB, t_CB = rig.camera_imu.R_CB, rig.camera_imu.t_CB
    errs_pos, errs_rot = [], []
    for w0 in np.arange(t_from, t_to - WINDOW_S / 2, WINDOW_S):
        a, b = np.searchsorted(ev["t"], [w0, w0 + WINDOW_S])
        ew, sw = ev[a:b], src[a:b]
        ids, uv = [], []
        for lid in rig.landmark_ids:
            sel = sw == lid
            if np.count_nonzero(sel) >= min_events:
                ids.append(lid)
                uv.append([ew["x"][sel].mean(), ew["y"][sel].mean()])
        if len(ids) < 4:
            continue
        uv = np.array(uv, dtype=np.float64)
        if undistort:
            uv = undistort_pixels(cam, uv)
        obj = np.array([P[i] for i in ids], dtype=np.float64)
        ok, rvec, tvec = cv2.solvePnP(obj, uv, K, None, flags=cv2.SOLVEPNP_SQPNP)
        assert ok
        R_CL = cv2.Rodrigues(rvec)[0]
        cam_L = (-R_CL.T @ tvec).ravel()
        tc = w0 + WINDOW_S / 2
        R_LB = res.trajectory.rotation([tc])[0]
        p_LB = res.trajectory.position([tc])[0]
        cam_L_true = p_LB - R_LB @ R_CB.T @ t_CB  # camera centre in L: p_LB + R_LB t_BC
        R_CL_true = R_CB @ R_LB.T
        errs_pos.append(np.linalg.norm(cam_L - cam_L_true))
        errs_rot.append(np.degrees(Rotation.from_matrix(R_CL @ R_CL_true.T).magnitude()))
    return np.array(errs_pos), np.array(errs_rot)


def test_pnp_on_event_centroids_reproduces_groundtruth_paper_square():
    res = simulate("paper-square", seed=1, duration_s=7.0)
    # 5-7 s: flying the first leg, 4-5 m from the rover, all 7 LEDs in view
    pos, rot = _pnp_errors(res, 5.0, 7.0)
    assert len(pos) >= 190
    # measured: median 1.1 mm, p95 2.1 mm (seed 1)
    assert np.median(pos) < 0.01 and np.percentile(pos, 95) < 0.02
    assert np.median(rot) < 0.2


def test_pnp_on_event_centroids_mars_far_with_distortion():
    res = simulate("mars-far", seed=2, duration_s=3.0)
    pos, rot = _pnp_errors(res, 2.0, 3.0)  # taking off 10 m from the rover
    assert len(pos) >= 95
    # measured: median 5 mm, p95 9 mm; without undistortion this would be off by the lens model
    assert np.median(pos) < 0.03 and np.percentile(pos, 95) < 0.05
    raw, _ = _pnp_errors(res, 2.0, 2.2, undistort=False)  # the lens model is really in the events
    assert np.median(raw) > 3 * np.median(pos)
    assert np.median(rot) < 0.2
