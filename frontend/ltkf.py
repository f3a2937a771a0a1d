"""Landmark tracking Kalman filter (LTKF), paper §IV-A, eq. 14-17.

The paper's 2-state filter per visible landmark, state ``c = (u, v)`` in *undistorted* pixels
(pinhole K, no distortion), here with a residual pixel velocity ``r`` beside it (below: the motion
the control does not explain, a bias on a moving rover, the translation in gyro-only mode); the
paper's form first. Prediction runs at the IMU rate with the control input ``u = L_s(u, v, Z, K) [v_C; w_C]``
(the pixel velocity of a static point seen by a moving camera), correction with the blob centroid
``c_j`` at the NVBM rate (100 Hz)::

    c_{k+1} = c_k + dt * L_s(c_k, Z_j) [v_C; w_C]        # eq. 16 (F = I, B = dt I)
    P_{k+1} = P_k + Q dt                                  # Q: px^2/s spectral density
    K = P (P + R)^-1;  c += K (z - c);  P = (I - K) P     # H = I (eq. 17)

Interaction matrix. The paper writes ``L_s`` with the camera velocity in L; the textbook form
(Chaumette & Hutchinson 2006) it cites is for the camera's own twist expressed in C, and that is
what is used here: with normalised coordinates ``x = (u - cx)/fx``, ``y = (v - cy)/fy``::

    x' = -v_x/Z + x v_z/Z + x y w_x - (1 + x^2) w_y + y w_z
    y' = -v_y/Z + y v_z/Z + (1 + y^2) w_x - x y w_y - x w_z

and ``u' = fx x'``, ``v' = fy y'``, which is the paper's matrix written in pixels centred on the
principal point. ``w_C = R_CB w_B`` comes from the gyro; ``v_C`` (the camera's velocity in C, lever
arm included) and the depths ``Z_j`` come from the back end's latest estimate.

Control from the rate's integral, re-predicted since the last correction. With ``F = I`` the
prediction is additive: the state at ``t`` after a track's last correction at ``t_a`` is
``c(t) = c(t_a) + int_{t_a}^{t} L_s [v_C; w_C] dt``. The caller may hand :meth:`Ltkf.set_control`
``theta``, the integral ``Theta(t)`` of ``w_C`` reconstructed from the gyro samples so far (and
``lever_C``, see below); the mean is then recomputed at every prediction from the track's
corrected state ``c(t_a)``::

    c(t) = c(t_a) + L_s(c_mid, Z) [v_C (t - t_a) + (Theta(t) - Theta(t_a)) x r_C;  Theta(t) - Theta(t_a)]

(``L_s`` at the midpoint ``c_mid`` of the displacement, ``r_C`` the camera centre relative to the
body origin, in C). This is still eq. 16 with ``F = I``: the sum of the per-step controls ``B u_k``
since the last correction, where each past step's control is the *current* best estimate of the
rate's integral over it. Why: the gyro samples a band-limited rate at 200 Hz while the motor
vibration sits at 20-60 Hz (3-10 samples a period); a step's integral from its two end samples
(trapezoid, or the control held from the previous sample) is off by up to ~30 % at 60 Hz, and
the samples that arrive after a step fix its integral (tests/frontend/test_ltkf.py: re-predicted
with the gyro model of :mod:`nvbm.frontend.gyro`, tracks under vibration beat the held rate).
``P`` is propagated step by step (``P += Q dt``) either way. Without ``theta`` the held ``w_C``
is integrated step by step (zero-order hold), as in the paper.

Gyro-only mode. The rotational columns of ``L_s`` do not depend on Z: when no back-end estimate is
fresh (start-up, link loss, or older than ``stale_s``), the prediction uses ``w`` alone, the
translational pixel motion is carried by the residual velocity below, and :attr:`Ltkf.mode` says
``"gyro-only"``.

Residual pixel velocity. The control explains a landmark's pixel motion only as well as its inputs
are known, and on a moving rover some of them are systematically off for seconds: the relative
rate ``w_B - R_BL w_L`` carries the rover gyro's bias (nobody estimates it; ``backend/rover.py``)
and the UAV gyro's residual bias, ~0.1-0.3 deg/s, i.e. 1-4 px/s at ``f`` = 772 px, a drift that a
2-state filter corrected at 100 Hz turns into a steady lag of ``drift * (1 - K) / (K f_c)`` px, as
large as the centroid noise; the back end's velocity is off by ~1-2 cm/s (~2 px/s at 5 m);
and in gyro-only mode the whole translation (and, before the back end's first fix, the rover's own
rotation) is missing: 100-400 px/s. Each track therefore carries, per axis, a second state ``r``,
the pixel velocity not in the control, as a random walk (a nearly-constant-velocity model)::

    c(t) = c(t_a) + [control displacement since t_a] + r (t - t_a),   r' = n_r
    F = [[1, dt], [0, 1]],  Q(dt) = [[q_c dt + q_r dt^3/3, q_r dt^2/2], [q_r dt^2/2, q_r dt]],  H = [1, 0]

(per axis; P, Q and R are isotropic, so the two axes are independent filters with the same gains).
With the full control ``r`` is a slowly drifting bias, ``q_r = q_residual_px2_per_s3`` (20: a few
px/s over a second, the rate of change of the rate's bias seen through the changing relative yaw and
of the TDKF's velocity error); in gyro-only mode ``r`` is the translation's pixel rate, which
changes with the UAV's relative acceleration ``f a / Z`` (~300 px/s^2 at 2 m/s^2, 5 m), sustained
for ~1 s: ``q_r = A^2 tau`` ~ 1e5 px^2/s^3 (``q_residual_gyro_only_px2_per_s3``), and the position
noise drops to ``q_gyro_only_px2_per_s`` = 50 (the translation is no longer noise). With the full
control throughout, ``q_r = 0`` and a zero initial residual variance, this is the paper's 2-state
filter. Measured (tests/test_ltkf_rover_e2e.py, tests/frontend/test_ltkf_residual.py): on a
driving rover the tracks beat the centroids with it and lose to them without; on the static
scenarios they are no worse.

Mode switches keep the predicted pixel velocity (control plus residual) continuous: on losing the
translation, each track's last translational pixel velocity ``L_v(c, Z) v_cam`` moves into ``r``;
on gaining it, it moves out of ``r``, and the full control's residual prior ``N(0,
p0_residual_px2_per_s2)`` is applied as a pseudo-measurement of ``r`` (what ``r`` held beyond the
translation, e.g. the rover's rotation before the relative rate was known, is mostly forgotten).
A switch re-anchors the tracks at the last prediction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numba import njit

from nvbm.messages.camera import distort_pixels, in_image, undistort_pixels
from nvbm.messages.checks import require_non_negative, require_positive
from nvbm.messages.rig import Camera


@dataclass(frozen=True)
class LtkfConfig:
    """LTKF tuning. Units: pixels (undistorted) and seconds."""

    q_px2_per_s: float = 2.0  # process noise with full (v, w, Z) control: unmodelled jerk, vibration
    q_gyro_only_px2_per_s: float = 50.0  # without translation (the residual velocity takes it)
    # the residual pixel velocity (module doc): its random walk with the full control (the rate's
    # bias and the velocity's error drift slowly) and without translation (it is the translation)
    q_residual_px2_per_s3: float = 20.0
    q_residual_gyro_only_px2_per_s3: float = 1.0e5
    p0_residual_px2_per_s2: float = 25.0  # its initial variance at creation ((5 px/s)^2) ...
    p0_residual_gyro_only_px2_per_s2: float = 4.0e4  # ... and without translation ((200 px/s)^2)
    r_px2: float = 0.09  # centroid measurement variance (0.3 px)^2
    p0_px2: float = 1.0  # initial variance at creation (a single centroid)
    max_unseen_s: float = 0.1  # remove a track not corrected for this long
    stale_s: float = 0.05  # back-end estimate older than this -> gyro-only
    view_margin_px: float = 0.0  # remove a track whose prediction leaves the sensor by this margin

    def __post_init__(self) -> None:
        require_positive("LtkfConfig", **{n: getattr(self, n) for n in (
            "q_px2_per_s", "q_gyro_only_px2_per_s", "r_px2", "p0_px2", "max_unseen_s", "stale_s")})
        require_non_negative("LtkfConfig", **{n: getattr(self, n) for n in (
            "q_residual_px2_per_s3", "q_residual_gyro_only_px2_per_s3", "p0_residual_px2_per_s2",
            "p0_residual_gyro_only_px2_per_s2")})


def interaction_matrix(camera: Camera, uv: np.ndarray, Z: np.ndarray | None) -> np.ndarray:
    """Pixel interaction matrices ``L_s`` for (N, 2) undistorted pixels, shape (N, 2, 6).

    Columns are ``[v_x, v_y, v_z, w_x, w_y, w_z]`` of the camera twist in C (m/s, rad/s).
    ``Z`` (N,) depths in metres; ``None`` gives zeros in the translational columns (gyro-only).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    fx, fy = camera.fx, camera.fy
    x = (uv[:, 0] - camera.cx) / fx
    y = (uv[:, 1] - camera.cy) / fy
    L = np.zeros((uv.shape[0], 2, 6))
    if Z is not None:
        iz = 1.0 / np.asarray(Z, dtype=np.float64).reshape(-1)
        L[:, 0, 0] = -iz
        L[:, 0, 2] = x * iz
        L[:, 1, 1] = -iz
        L[:, 1, 2] = y * iz
    L[:, 0, 3] = x * y
    L[:, 0, 4] = -(1.0 + x * x)
    L[:, 0, 5] = y
    L[:, 1, 3] = 1.0 + y * y
    L[:, 1, 4] = -x * y
    L[:, 1, 5] = -x
    L[:, 0, :] *= fx
    L[:, 1, :] *= fy
    return L


def pixel_motion(camera: Camera, uv, Z: float | None, v_C, w_C) -> tuple[float, float]:
    """``L_s(u, v, Z) [v_C; w_C]`` for one undistorted pixel ``uv`` (2,), in px/s (eq. 15).

    The same as :func:`interaction_matrix` times the twist, in scalar arithmetic (a single point,
    where numpy's per-call overhead dominates). ``Z`` (m) and ``v_C`` (3,) m/s may be ``None``
    (the depth-free rotational part alone); ``w_C`` (3,) rad/s.
    """
    x = (float(uv[0]) - camera.cx) / camera.fx
    y = (float(uv[1]) - camera.cy) / camera.fy
    wx, wy, wz = w_C[0], w_C[1], w_C[2]
    xd = x * y * wx - (1.0 + x * x) * wy + y * wz
    yd = (1.0 + y * y) * wx - x * y * wy - x * wz
    if Z is not None and v_C is not None:
        iz = 1.0 / Z
        xd += (-v_C[0] + x * v_C[2]) * iz
        yd += (-v_C[1] + y * v_C[2]) * iz
    return camera.fx * xd, camera.fy * yd


@njit(cache=True)
def _repredict_means(anchors, t_a, t_s, dth, Z, v_C, lever_C, full, fx, fy, cx, cy):  # pragma: no cover
    """(N, 2) means at ``t_s`` from (N, 2) anchors at (N,) ``t_a`` (:meth:`Ltkf._repredict`), compiled.

    ``dth`` (N, 3) rotation since each anchor (rad); with ``full``, ``Z`` (N,) depths (m), ``v_C``
    (3,) body-origin velocity in C (m/s) and ``lever_C`` (3,) the camera centre from it (m, zeros
    for none): translation ``v_C (t_s - t_a) + dth x lever_C``. ``L_s`` at the displacement's
    midpoint; the arithmetic of :func:`pixel_motion`.
    """
    n = anchors.shape[0]
    out = np.empty((n, 2))
    for k in range(n):
        wx, wy, wz = dth[k, 0], dth[k, 1], dth[k, 2]
        a0, a1 = anchors[k, 0], anchors[k, 1]
        if full:
            dt = t_s - t_a[k]
            v0 = v_C[0] * dt + (wy * lever_C[2] - wz * lever_C[1])
            v1 = v_C[1] * dt + (wz * lever_C[0] - wx * lever_C[2])
            v2 = v_C[2] * dt + (wx * lever_C[1] - wy * lever_C[0])
            iz = 1.0 / Z[k]
        u0, u1 = a0, a1
        for _ in range(2):  # the displacement, then L_s at its midpoint
            x = (u0 - cx) / fx
            y = (u1 - cy) / fy
            xd = x * y * wx - (1.0 + x * x) * wy + y * wz
            yd = (1.0 + y * y) * wx - x * y * wy - x * wz
            if full:
                xd += (-v0 + x * v2) * iz
                yd += (-v1 + y * v2) * iz
            du, dv = fx * xd, fy * yd
            u0, u1 = a0 + 0.5 * du, a1 + 0.5 * dv
        out[k, 0] = a0 + du
        out[k, 1] = a1 + dv
    return out


@dataclass
class Track:
    """One landmark's filter: state (2,) undistorted px, covariance (2, 2) px^2.

    ``x_anchor`` (2,) is the state at ``t_anchor_s``, the last correction (or, after a prediction
    without ``theta``, the last prediction): the mean is re-predicted from it (module doc).
    ``r`` (2,) px/s is the residual pixel velocity, the motion the control does not explain; ``P``
    is the position's (diagonal) covariance, ``p_cr`` and ``p_rr`` the per-axis cross- and
    residual variances of the (position, residual) pair (module doc).
    """

    landmark_id: int
    x: np.ndarray
    P: np.ndarray
    t_created_s: float
    t_updated_s: float
    n_updates: int = 1
    x_anchor: np.ndarray | None = None
    t_anchor_s: float | None = None
    r: np.ndarray = field(default_factory=lambda: np.zeros(2))  # residual pixel velocity (u, v), px/s
    p_cr: np.ndarray = field(default_factory=lambda: np.zeros(2))  # cov(position, residual) per axis, px^2/s
    p_rr: np.ndarray = field(default_factory=lambda: np.zeros(2))  # var(residual) per axis, px^2/s^2

    def __post_init__(self) -> None:
        if self.x_anchor is None:
            self.x_anchor = self.x.copy()
            self.t_anchor_s = self.t_updated_s


_ZERO3 = (0.0, 0.0, 0.0)
Theta = Callable[[np.ndarray], np.ndarray]  # (M,) times (s) -> (M, 3) integral of w_C (rad)


@dataclass
class _Control:
    w_C: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v_C: np.ndarray | None = None
    depths: dict[int, float] | None = None
    theta: Theta | None = None
    lever_C: np.ndarray | None = None


class Ltkf:
    """The set of per-landmark LTKFs with a common clock.

    The filter keeps its own time ``t_s`` (camera clock). :meth:`set_control` sets the zero-order-hold
    control (gyro in C, and, when fresh, camera velocity and depths); :meth:`predict_to` advances every
    track with it; :meth:`update` corrects (or creates) one landmark's track.
    """

    def __init__(self, camera: Camera, config: LtkfConfig | None = None):
        self.camera = camera
        self.config = config or LtkfConfig()
        self.tracks: dict[int, Track] = {}
        self.t_s: float | None = None
        self._u = _Control()
        self._dist_of: Camera | None = None  # the camera `_distorted` was decided for
        self._distorted = False
        self._full: bool | None = None  # whether the last prediction's control had the translation
        self._last_trans: tuple[np.ndarray, dict[int, float]] | None = None  # its (v_cam_C, depths)

    @property
    def mode(self) -> str:
        """``"full"`` when predicting with (v, w, Z), ``"gyro-only"`` otherwise."""
        return "full" if self._u.v_C is not None else "gyro-only"

    @property
    def control(self) -> tuple[np.ndarray, np.ndarray | None, dict[int, float] | None]:
        """The held control ``(w_C, v_C, depths)``; ``v_C``/``depths`` are None in gyro-only mode."""
        return self._u.w_C, self._u.v_C, self._u.depths

    def set_control(
        self,
        w_C: np.ndarray,
        v_C: np.ndarray | None = None,
        depths: dict[int, float] | None = None,
        *,
        theta: Theta | None = None,
        lever_C: np.ndarray | None = None,
    ) -> None:
        """Set the control input held until the next call.

        Args:
            w_C: (3,) camera angular rate in C, rad/s.
            v_C: (3,) linear velocity in C, m/s, or None (gyro-only): of the camera centre; with
                ``lever_C``, of the body origin (the rotation's share is then added from ``theta``).
            depths: landmark id -> depth Z in C (m); required with ``v_C``.
            theta: optional ``Theta(t)``, (M,) times -> (M, 3) integral of ``w_C`` (rad, any
                origin), covering every track's last correction up to the prediction times: the
                mean is then re-predicted from each track's last correction (module doc).
            lever_C: (3,) camera centre relative to the body origin, in C (m); used with ``theta``.
        """
        w_C = np.asarray(w_C, dtype=np.float64).reshape(3)
        if v_C is not None:
            v_C = np.asarray(v_C, dtype=np.float64).reshape(3)
            if depths is None:
                raise ValueError("set_control: depths are required with v_C")
        if lever_C is not None:
            if theta is None:
                raise ValueError("set_control: lever_C needs theta")
            lever_C = np.asarray(lever_C, dtype=np.float64).reshape(3)
        self._u = _Control(w_C, v_C, depths, theta, lever_C)

    def predict_to(self, t_s: float) -> None:
        """Advance every track to ``t_s`` with the held control (eq. 16)."""
        if self.t_s is None or t_s <= self.t_s:
            self.t_s = t_s if self.t_s is None else max(self.t_s, t_s)
            return
        t_prev, dt = self.t_s, t_s - self.t_s
        self.t_s = t_s
        u = self._u
        tracks = list(self.tracks.values())
        full = u.v_C is not None and u.depths is not None
        if full:
            Z = [u.depths.get(tr.landmark_id, 0.0) for tr in tracks]
            full = all(z > 0.05 for z in Z)
        if tracks and self._full is not None and full != self._full:
            self._switch(tracks, full, Z if full else None, t_prev)
        self._full = full
        if full:
            self._last_trans = (self._v_cam(), u.depths)
        if not tracks:
            return
        c = self.config
        qc = c.q_px2_per_s if full else c.q_gyro_only_px2_per_s
        qr = c.q_residual_px2_per_s3 if full else c.q_residual_gyro_only_px2_per_s3
        # 2-vectors and 2x2 matrices as Python floats: numpy's per-call overhead on arrays this
        # small is ~10x the arithmetic
        if u.theta is not None:
            self._repredict(tracks, t_s, Z if full else None)
        else:
            w = u.w_C.tolist()
            v = u.v_C.tolist() if full else None
            for k, tr in enumerate(tracks):
                du, dv = pixel_motion(self.camera, tr.x, Z[k] if full else None, v, w)  # eq. 15
                x0, x1 = tr.x.tolist()
                r0, r1 = tr.r.tolist()
                tr.x = np.array([x0 + dt * (du + r0), x1 + dt * (dv + r1)])  # x = F x + B u
                tr.x_anchor, tr.t_anchor_s = tr.x, t_s
        # P = F P F' + Q(dt) per axis, F = [[1, dt], [0, 1]] on (position, residual); Q of a white
        # position noise qc and a random-walk residual qr: [[qc dt + qr dt^3/3, qr dt^2/2], [., qr dt]]
        a_cc = qc * dt + qr * dt ** 3 / 3.0
        a_cr = 0.5 * qr * dt * dt
        a_rr = qr * dt
        for tr in tracks:
            (p00, _), (_, p11) = tr.P.tolist()
            cr0, cr1 = tr.p_cr.tolist()
            rr0, rr1 = tr.p_rr.tolist()
            p00 += 2.0 * dt * cr0 + dt * dt * rr0 + a_cc
            p11 += 2.0 * dt * cr1 + dt * dt * rr1 + a_cc
            tr.P = np.array([[p00, 0.0], [0.0, p11]])
            tr.p_cr = np.array([cr0 + dt * rr0 + a_cr, cr1 + dt * rr1 + a_cr])
            tr.p_rr = np.array([rr0 + a_rr, rr1 + a_rr])

    def _v_cam(self) -> np.ndarray:
        """The held control's camera-centre velocity in C (m/s): ``v_C``, plus ``w_C x r_C`` with a lever arm."""
        u = self._u
        return u.v_C if u.lever_C is None else u.v_C + np.cross(u.w_C, u.lever_C)

    def _switch(self, tracks: list[Track], full: bool, Z: list[float] | None, t_prev: float) -> None:
        """The control gains (``full``) or loses the translation at ``t_prev`` (the tracks' time):
        move its pixel velocity ``L_v(c, Z) v_cam`` out of (into) each track's residual, so that
        control plus residual, the track's predicted pixel velocity, is unchanged by the switch;
        on gaining it, the residual's prior in full mode is applied (module doc)."""
        if full:
            v, depths = self._v_cam(), {tr.landmark_id: z for tr, z in zip(tracks, Z)}
            sign = -1.0
        elif self._last_trans is not None:
            (v, depths), sign = self._last_trans, 1.0
        else:
            return
        vl = v.tolist()
        p0 = self.config.p0_residual_px2_per_s2
        for tr in tracks:
            z = depths.get(tr.landmark_id, 0.0)
            if z > 0.05:
                du, dv = pixel_motion(self.camera, tr.x, z, vl, _ZERO3)  # the translational columns alone
                r0, r1 = tr.r.tolist()
                tr.r = np.array([r0 + sign * du, r1 + sign * dv])
            if full:
                # the full control's residual is small, N(0, p0_residual): a pseudo-measurement
                # r = 0 with that variance, H = [0, 1] on (position, residual), per axis
                x, r, P = tr.x.tolist(), tr.r.tolist(), [tr.P[0, 0], tr.P[1, 1]]
                cr, rr = tr.p_cr.tolist(), tr.p_rr.tolist()
                for k in range(2):
                    s = rr[k] + p0
                    if s <= 0.0:
                        continue
                    x[k] -= cr[k] / s * r[k]
                    r[k] *= p0 / s
                    P[k] -= cr[k] * cr[k] / s
                    cr[k] *= p0 / s
                    rr[k] *= p0 / s
                tr.x, tr.r = np.array(x), np.array(r)
                tr.P = np.array([[P[0], 0.0], [0.0, P[1]]])
                tr.p_cr, tr.p_rr = np.array(cr), np.array(rr)
            tr.x_anchor, tr.t_anchor_s = tr.x, t_prev  # re-predicted from here with the new control

    def _repredict(self, tracks: list[Track], t_s: float, Z: list[float] | None) -> None:
        """Mean at ``t_s`` from each track's anchor with the rate integral ``theta`` (module doc)."""
        u = self._u
        n = len(tracks)
        t_q = np.array([tr.t_anchor_s for tr in tracks] + [t_s], dtype=np.float64)  # anchors, then t_s
        t_a = t_q[:-1]
        th = u.theta(t_q)
        dth = np.ascontiguousarray(th[-1] - th[:-1], dtype=np.float64)  # (N, 3) rotation since each anchor, rad
        anchors = np.array([tr.x_anchor.tolist() for tr in tracks], dtype=np.float64).reshape(n, 2)
        cam = self.camera
        full = Z is not None
        z = np.array(Z, dtype=np.float64) if full else np.zeros(n)
        v_C = u.v_C if full else np.zeros(3)
        lever = u.lever_C if (full and u.lever_C is not None) else np.zeros(3)
        x = _repredict_means(anchors, t_a, float(t_s), dth, z, v_C, lever, full, cam.fx, cam.fy, cam.cx, cam.cy)
        for tr, xk, ta in zip(tracks, x, t_a.tolist()):
            tr.x = xk + tr.r * (t_s - ta)  # the residual velocity since the anchor

    def update(self, landmark_id: int, z_uv: np.ndarray | None, t_s: float, r_px2: float | None = None) -> Track | None:
        """Correct (or create) a track with a centroid ``z_uv`` (2,) undistorted px at ``t_s``.

        ``z_uv=None`` is a no-op. The filter is first advanced to ``t_s``.
        """
        if z_uv is None:
            return self.tracks.get(landmark_id)
        z0, z1 = np.asarray(z_uv, dtype=np.float64).reshape(2).tolist()
        self.predict_to(t_s)
        r = float(self.config.r_px2 if r_px2 is None else r_px2)  # R = r I
        tr = self.tracks.get(landmark_id)
        if tr is None:
            p0 = self.config.p0_px2
            tr = Track(landmark_id, np.array([z0, z1]), np.array([[p0, 0.0], [0.0, p0]]), t_s, t_s)
            c = self.config
            pr = c.p0_residual_px2_per_s2 if self._full else c.p0_residual_gyro_only_px2_per_s2
            tr.p_rr = np.array([pr, pr])
            tr.t_anchor_s = self.t_s
            self.tracks[landmark_id] = tr
            return tr
        # per axis on (position, residual), H = [1, 0]: S = p_cc + r, K = (p_cc, p_cr) / S
        (p00, _), (_, p11) = tr.P.tolist()
        cr0, cr1 = tr.p_cr.tolist()
        rr0, rr1 = tr.p_rr.tolist()
        s0, s1 = p00 + r, p11 + r
        x0, x1 = tr.x.tolist()
        e0, e1 = z0 - x0, z1 - x1
        tr.x = np.array([x0 + p00 / s0 * e0, x1 + p11 / s1 * e1])  # x = x + K (z - H x)
        r0, r1 = tr.r.tolist()
        tr.r = np.array([r0 + cr0 / s0 * e0, r1 + cr1 / s1 * e1])
        # P = (I - K H) P
        tr.P = np.array([[p00 * r / s0, 0.0], [0.0, p11 * r / s1]])
        tr.p_cr = np.array([cr0 * r / s0, cr1 * r / s1])
        tr.p_rr = np.array([rr0 - cr0 * cr0 / s0, rr1 - cr1 * cr1 / s1])
        tr.x_anchor, tr.t_anchor_s = tr.x, self.t_s  # the state is at the filter's time
        tr.t_updated_s = t_s
        tr.n_updates += 1
        return tr

    def prune(self) -> list[int]:
        """Remove tracks unseen for ``max_unseen_s`` or whose prediction left the sensor; return their ids."""
        if self.t_s is None or not self.tracks:
            return []
        ids = list(self.tracks)
        cam = self.camera
        if self._dist_of is not cam:  # the camera is frozen: decide the distortion once per camera
            self._dist_of, self._distorted = cam, cam.has_distortion
        if self._distorted:
            X = np.array([self.tracks[i].x for i in ids])
            inside = in_image(cam, distort_pixels(cam, X), self.config.view_margin_px).tolist()
        else:  # messages.camera.in_image's test on Python floats (NaN is outside), for a few tracks
            m = float(self.config.view_margin_px)
            u_lo, u_hi, v_lo, v_hi = -0.5 + m, cam.width - 0.5 - m, -0.5 + m, cam.height - 0.5 - m
            inside = []
            for i in ids:
                u, v = self.tracks[i].x.tolist()
                inside.append(u_lo <= u <= u_hi and v_lo <= v <= v_hi)
        gone = [
            i
            for k, i in enumerate(ids)
            if not inside[k] or self.t_s - self.tracks[i].t_updated_s > self.config.max_unseen_s
        ]
        for i in gone:
            del self.tracks[i]
        return gone

    def set_camera(self, camera: Camera) -> None:
        """Switch to new intrinsics/distortion (a new calibration): each track's state and anchor are
        carried to the new undistorted pixels of the same raw sensor pixel (distorted with the old
        camera, undistorted with the new one), so a track goes on where the sensor sees the spot."""
        old = self.camera
        if camera == old:
            return
        for tr in self.tracks.values():
            X = np.array([tr.x, tr.x_anchor], dtype=np.float64)
            raw = distort_pixels(old, X) if old.has_distortion else X
            new = undistort_pixels(camera, raw) if camera.has_distortion else raw
            tr.x, tr.x_anchor = new[0].copy(), new[1].copy()
        self.camera = camera

    def reset(self) -> None:
        self.tracks.clear()
        self.t_s = None
        self._u = _Control()
        self._full = None
        self._last_trans = None
