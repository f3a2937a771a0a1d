"""Calibration variables of the smoother (both forms): which exist, their keys and priors, the
projection factors that use them, the clock-offset factor, and the posterior as a
:class:`~nvbm.messages.calibration.Calibration`.

Only what the rig declares in ``[uncertainty]`` becomes a variable (DESIGN "Calibration"); a rig
that declares nothing, or ``SmootherConfig.calibration = "fixed"``, gets today's factors bit for
bit (:func:`calibration_variables` returns ``None``). Variables (``gtsam.symbol_shorthand``; X V B
L are the states and landmarks):

* ``K(0)`` -- intrinsics, when ``principal_px`` or ``distortion`` is declared (``focal_rel``
  too with :data:`ESTIMATE_FOCAL`; by default a declared focal length stays at its prior):
  ``Cal3_S2`` on undistorted pixels for a pinhole lens, ``Cal3DS2`` (fx fy s u0 v0 k1 k2 p1 p2) on
  raw pixels for a distorted one -- the raw centroid is the front end's undistorted one distorted
  back with the rig's coefficients (:func:`nvbm.messages.camera.distort_pixels`, the inverse of its
  undistortion to ~1e-12). ``k3`` stays at the rig's value, which must then be 0 (Cal3DS2 has no
  k3); with ``k3 != 0`` the intrinsics are estimated on the undistorted pixels instead.
* ``E(0)`` -- the camera pose in B, ``T_BC`` (GTSAM's ``body_P_sensor``), when ``R_CB_deg`` or
  ``t_CB_m`` is declared (the lever arm itself held: :data:`ESTIMATE_LEVER_ARM`). Its tangent
  is right-multiplied, ``T_BC Exp([θ_C, ν_C])``: a rotation about C's axes and a translation
  along them, which is how the rig states the sigmas of ``R_CB`` (``p_C = R_CB p_B + t_CB``) and
  of ``t_CB`` (``δt_CB = -ν_C`` to first order).
* ``D(0)`` -- the clock-offset correction ``δ`` (s, a 1-vector), when ``time_offset_s`` is
  declared and the form asks for it (``clock_variable``): the true offset is the rig's plus
  ``δ``. The caller puts IMU samples on the camera clock with the rig's offset, so the
  IMU-propagated state at keyframe time ``t`` is the body at true camera time ``t + δ``, where the
  landmark is seen at ``z(t + δ) ≈ z(t) + δ ż(t)``. The clock factor (:func:`clock_factor`) is
  the projection factor with that shift, ``ż`` the landmark's pixel velocity from the
  neighbouring windows' centroids (:func:`pixel_velocities`). It is a Python ``CustomFactor``
  (hundreds of µs per linearisation), and it must carry *every* projection: on a subset, the
  unshifted projections of the other keyframes pin the trajectory to the camera clock and ``δ``
  is pulled to its prior (a 1 ms error on a 5 s flight, every 5th keyframe shifted: -0.13 ms
  found). The batch form therefore estimates the offset by its profile likelihood instead
  (``BatchSmoother``: the stock graph solved at a few offsets, the IMU re-integrated on each
  clock) and passes ``clock_variable=False``.
* The landmark map ``L(i)``: online, one persistent variable per landmark for the whole run
  (segment 0's keys), held by its survey prior ``position_sigma_m``; all views of a landmark
  then inform one position, so the survey's errors in the map's shape are corrected (its gauge
  is not). The front end's centroid errors are correlated over ~0.5 s: weighed as white noise
  at 100 keyframes/s the views outweigh the survey and the map learns the errors as its shape
  (on an exact survey the pose error grows, and a free focal length goes confidently wrong with
  it). The batch form therefore solves in two stages (:data:`MAP_TWO_STAGE`): the calibration
  variables and the map on decimated keyframes with each projection's information divided by
  the correlation length, then the poses with the fixed form's graph on the refined rig (its
  intrinsics, mount and clock; the landmarks the survey's: ``batch.POSE_STAGE_LEARNED_MAP``).

A component the rig does not declare (say the focal length when only ``principal_px`` is, or the
lever arm when only the mount is) is held by a prior of :data:`HELD_SIGMA` of its unit: the
variable exists, the component does not move.

What a flight cannot observe stays at its prior: the map's gauge (its 6-DOF frame and its scale,
which trades with the focal length at these ranges), a lever arm of millimetres, and a clock
offset without rotation. :meth:`CalibrationVariables.calibration` reads the posterior values and
marginal sigmas and lists as ``observed`` the parameters whose posterior sigma is below
:data:`OBSERVED_RATIO` times the prior's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import gtsam_unstable
import numpy as np
from gtsam.symbol_shorthand import D, E, K

from nvbm.messages.calibration import Calibration
from nvbm.messages.camera import distort_pixels
from nvbm.messages.rig import Camera, Rig, Uncertainty

from .config import CALIBRATION_MODES

#: Centroids more than this apart in time do not give a pixel velocity (s).
CLOCK_MAX_DT_S = 0.035
#: The lever arm ``t_CB`` is a variable only when this is True: a flight of seconds hardly excites
#: millimetres of it, and free it trades with range (along the optical axis) and with the map
#: (simulated 12 s runs moved it 2 mm off an exact rig and further from the truth on a
#: miscalibrated one, the position error growing with it). Held, it stays at its prior and the
#: posterior says so (sigma = the declared one, not ``observed``).
ESTIMATE_LEVER_ARM = False
#: The focal length is a variable only when this is True. At these ranges it trades with range
#: (``r ∝ f`` for a given image) and the map's scale; only perspective across the LEDs' depth
#: spread, the IMU's metric motion and rotation against the gyro separate them. Weighed as white
#: noise, the correlated centroid errors pulled a free focal length confidently wrong (simulated
#: 12 s flights, exact rig: +0.1 % at 4-7 m); with the two-stage solve's honest weights it stays
#: within 0.02 % of an exact rig but a 0.3 % error hardly moves either (the flights do not
#: observe it), and the 0.02 % it wanders at 10-14 m costs a third more position error there, so
#: a declared ``focal_rel`` stays at its prior.
ESTIMATE_FOCAL = False
#: The batch form solves in two stages when True: a calibration solve (the calibration variables
#: and the persistent map on keyframes :data:`MAP_STRIDE_S` apart, each projection's information
#: divided by the centroid errors' correlation length :data:`MAP_CORRELATION_S` in those
#: keyframes), then a pose solve: the fixed form's graph (landmark-memory segments) on the rig
#: the first stage refined. The front end's centroid errors are correlated over ~0.3-1.3 s
#: (simulated: autocorrelation ~0.9 at 0.2 s, ~0.3 at 1 s): counted as white at 100 keyframes/s
#: they outweigh the survey and the map learns the centroids' biases as its shape.
MAP_TWO_STAGE = True
#: Keyframe spacing of the calibration solve (s).
MAP_STRIDE_S = 0.05
#: Correlation length of the centroid errors (s): the calibration solve's projections count one
#: independent view per this time.
MAP_CORRELATION_S = 0.5
#: A parameter is "observed" when its posterior sigma is below this times its prior sigma.
OBSERVED_RATIO = 0.7
#: Prior sigma of a component of a calibration variable the rig does not declare (px, rad, m, s;
#: relative for the focal length): held where it is.
HELD_SIGMA = 1e-7


def calibration_online(rig: Rig, mode: str) -> bool:
    """Whether the smoother estimates calibration variables for ``rig`` under ``mode``."""
    if mode not in CALIBRATION_MODES:
        raise ValueError(f"SmootherConfig.calibration: expected one of {CALIBRATION_MODES}, got {mode!r}")
    if mode == "fixed":
        return False
    if mode == "online":
        return True
    return rig.uncertainty.declared


def calibration_variables(rig: Rig, mode: str, *, clock_variable: bool = True) -> "CalibrationVariables | None":
    """The calibration variables of ``rig`` under ``mode``, or ``None`` (today's factors)."""
    return CalibrationVariables(rig, clock_variable=clock_variable) if calibration_online(rig, mode) else None


def scaled_px_noise(cfg, scale: float):
    """The projections' noise model of ``cfg`` (``sigma_px``, ``robust``) with its sigma times ``scale``."""
    base = gtsam.noiseModel.Isotropic.Sigma(2, cfg.sigma_px * scale)
    m = gtsam.noiseModel.mEstimator
    if cfg.robust == "huber":
        return gtsam.noiseModel.Robust.Create(m.Huber.Create(cfg.robust_k), base)
    if cfg.robust == "cauchy":
        return gtsam.noiseModel.Robust.Create(m.Cauchy.Create(cfg.robust_k), base)
    return base


def _held(v) -> np.ndarray:
    return np.full(3, HELD_SIGMA) if v is None else np.asarray(v, dtype=np.float64)


@dataclass
class _Prior:
    key: int
    sigmas: np.ndarray


class CalibrationVariables:
    """The calibration variables of one rig (see the module docstring), their priors and factors.

    Attributes:
        intrinsics, extrinsic: which variables exist.
        clock: the clock offset is declared; clock_variable: it is the variable ``D(0)``.
        distorted: the intrinsics are a ``Cal3DS2`` on raw pixels (else ``Cal3_S2`` on undistorted).
        persistent_map: the landmarks are one variable each for the whole run (always, online).
    """

    def __init__(self, rig: Rig, *, clock_variable: bool = True):
        u = rig.uncertainty
        cam = rig.camera
        self.rig = rig
        focal = u.focal_rel if ESTIMATE_FOCAL else None
        self.intrinsics = any(v is not None for v in (focal, u.principal_px, u.distortion))
        # The intrinsics' stock factor (ProjectionFactorPPPC) takes T_BC as a variable too: with
        # no extrinsic declared it exists, held (HELD_SIGMA).
        self.extrinsic = u.R_CB_deg is not None or u.t_CB_m is not None or self.intrinsics
        self.clock = u.time_offset_s is not None
        self.clock_variable = self.clock and clock_variable
        self.persistent_map = True
        self.distorted = (self.intrinsics and (cam.has_distortion or u.distortion is not None)
                          and cam.distortion[4] == 0.0)
        self.K0 = gtsam.Cal3_S2(cam.fx, cam.fy, 0.0, cam.cx, cam.cy)
        if self.distorted:
            k1, k2, p1, p2, _ = cam.distortion
            self.K0_var = gtsam.Cal3DS2(cam.fx, cam.fy, 0.0, cam.cx, cam.cy, k1, k2, p1, p2)
        else:
            self.K0_var = self.K0
        self.T_BC0 = gtsam.Pose3(rig.camera_imu.T_BC)
        self._camera_cls = gtsam.PinholeCameraCal3DS2 if self.distorted else gtsam.PinholeCameraCal3_S2
        self.priors: list[_Prior] = []
        if self.intrinsics:
            f = focal if focal is not None else HELD_SIGMA
            c = u.principal_px if u.principal_px is not None else HELD_SIGMA
            sig = [f * cam.fx, f * cam.fy, HELD_SIGMA, c, c]
            if self.distorted:
                d = u.distortion if u.distortion is not None else (0.0,) * 5
                sig += [x if x > 0 else HELD_SIGMA for x in d[:4]]
            self.priors.append(_Prior(K(0), np.asarray(sig, dtype=np.float64)))
        if self.extrinsic:
            rot = np.radians(u.R_CB_deg) if u.R_CB_deg is not None else None
            lever = u.t_CB_m if ESTIMATE_LEVER_ARM else None
            self.priors.append(_Prior(E(0), np.r_[_held(rot), _held(lever)]))
        if self.clock_variable:
            self.priors.append(_Prior(D(0), np.array([u.time_offset_s])))

    # ------------------------------------------------------------------------------------------
    @property
    def keys(self) -> list[int]:
        """The calibration variables' keys (not the landmarks)."""
        return [p.key for p in self.priors]

    def add_priors(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """Insert the calibration variables at the rig's values, each held by its declared prior."""
        for p in self.priors:
            noise = gtsam.noiseModel.Diagonal.Sigmas(p.sigmas)
            if p.key == K(0):
                values.insert(p.key, self.K0_var)
                if self.distorted:
                    graph.add(gtsam.PriorFactorCal3DS2(p.key, self.K0_var, noise))
                else:
                    graph.add(gtsam.PriorFactorCal3_S2(p.key, self.K0_var, noise))
            elif p.key == E(0):
                values.insert(p.key, self.T_BC0)
                graph.add(gtsam.PriorFactorPose3(p.key, self.T_BC0, noise))
            else:
                values.insert(p.key, np.zeros(1))
                graph.add(gtsam.PriorFactorVector(p.key, np.zeros(1), noise))

    def landmark_segment(self, segment: int) -> int:
        """The landmark-memory segment whose variables a keyframe of ``segment`` sees."""
        return 0 if self.persistent_map else segment

    def measurement(self, uv_undist: np.ndarray) -> np.ndarray:
        """(N, 2) what the projection factors compare with: raw pixels for a distorted lens
        (the rig's undistortion inverted), else the undistorted ones."""
        return distort_pixels(self.rig.camera, uv_undist) if self.distorted else np.asarray(uv_undist, np.float64)

    def projection(self, z: np.ndarray, noise, pose_key: int, point_key: int):
        """The stock C++ projection factor of one centroid ``z`` (from :meth:`measurement`)."""
        if self.intrinsics:
            pu = gtsam_unstable
            cls = pu.ProjectionFactorPPPCCal3DS2 if self.distorted else pu.ProjectionFactorPPPCCal3_S2
            return cls(z, noise, pose_key, E(0), point_key, K(0))
        if self.extrinsic:
            return gtsam_unstable.ProjectionFactorPPPCal3_S2(z, noise, pose_key, E(0), point_key, self.K0)
        return gtsam.GenericProjectionFactorCal3_S2(z, noise, pose_key, point_key, self.K0, False, False, self.T_BC0)

    def clock_projection(self, z: np.ndarray, zdot: np.ndarray, noise, pose_key: int, point_key: int):
        """The projection factor of one centroid with the clock shift (:func:`clock_factor`)."""
        return clock_factor(z, zdot, noise, pose_key, point_key,
                            E(0) if self.extrinsic else self.T_BC0,
                            K(0) if self.intrinsics else self.K0,
                            D(0) if self.clock_variable else None, self._camera_cls)

    # ------------------------------------------------------------------------------------------
    def calibration(self, values: gtsam.Values, marginals: gtsam.Marginals | None, landmark_keys: list[int],
                    *, version: int = 1, t_s: float = math.nan,
                    clock: tuple[float, float] | None = None) -> Calibration:
        """The posterior as a :class:`Calibration`: values from ``values``, sigmas from
        ``marginals`` (``None``: the prior sigmas), landmarks ``landmark_keys`` in the rig's id
        order (sorted ids). ``clock``: ``(δ, sigma)`` of the offset correction when it is not the
        variable ``D(0)`` (the batch form's profile)."""
        rig, u = self.rig, self.rig.uncertainty
        cam = rig.camera
        sig: dict = {}
        observed: list[str] = []

        def cov(key: int, n: int) -> np.ndarray | None:
            return None if marginals is None else np.asarray(marginals.marginalCovariance(key)).reshape(n, n)

        def note(name: str, post, prior) -> None:
            sig[name] = post
            post_a, prior_a = np.atleast_1d(post), np.atleast_1d(prior)
            if np.any(post_a < OBSERVED_RATIO * prior_a):
                observed.append(name)

        camera = cam
        if self.intrinsics:
            k = values.atCal3DS2(K(0)) if self.distorted else values.atCal3_S2(K(0))
            vec = np.asarray(k.vector(), dtype=np.float64)
            dist = cam.distortion
            if self.distorted:
                dist = (float(vec[5]), float(vec[6]), float(vec[7]), float(vec[8]), cam.distortion[4])
            camera = Camera(cam.width, cam.height, float(vec[0]), float(vec[1]), float(vec[3]), float(vec[4]), dist)
            c = cov(K(0), vec.size)
            s = np.sqrt(np.diag(c)) if c is not None else self.priors[0].sigmas
            if u.focal_rel is not None and ESTIMATE_FOCAL:
                note("focal_rel", float(0.5 * (s[0] / vec[0] + s[1] / vec[1])), u.focal_rel)
            if u.principal_px is not None:
                note("principal_px", float(0.5 * (s[3] + s[4])), u.principal_px)
            if u.distortion is not None and self.distorted:
                post = tuple(float(x) if p > 0 else 0.0 for x, p in zip(s[5:9], u.distortion[:4])) + (0.0,)
                note("distortion", post, tuple(p if p > 0 else math.inf for p in u.distortion[:4]) + (math.inf,))
        if u.focal_rel is not None and not (self.intrinsics and ESTIMATE_FOCAL):
            sig["focal_rel"] = float(u.focal_rel)  # held: stays at its prior
        R_CB = np.array(rig.camera_imu.R_CB, dtype=np.float64)
        t_CB = np.array(rig.camera_imu.t_CB, dtype=np.float64)
        if self.extrinsic:
            T = values.atPose3(E(0))
            R_BC = T.rotation().matrix()
            R_CB = R_BC.T
            t_CB = -R_CB @ np.asarray(T.translation(), dtype=np.float64)
            c = cov(E(0), 6)
            s = np.sqrt(np.diag(c)) if c is not None else next(p.sigmas for p in self.priors if p.key == E(0))
            if u.R_CB_deg is not None:
                note("R_CB_deg", np.degrees(s[:3]), u.R_CB_deg)
            if u.t_CB_m is not None:
                note("t_CB_m", s[3:].copy() if ESTIMATE_LEVER_ARM else np.asarray(u.t_CB_m, dtype=np.float64), u.t_CB_m)
        offset = float(rig.camera_imu.time_offset_s)
        if self.clock_variable:
            offset += float(values.atVector(D(0))[0])
            c = cov(D(0), 1)
            note("time_offset_s", float(math.sqrt(c[0, 0])) if c is not None else float(u.time_offset_s),
                 u.time_offset_s)
        elif self.clock:
            delta, sd = clock if clock is not None else (0.0, float(u.time_offset_s))
            offset += float(delta)
            note("time_offset_s", float(sd), u.time_offset_s)
        if u.gravity_tilt_deg is not None:
            sig["gravity_tilt_deg"] = u.gravity_tilt_deg  # estimated by the IMU side, not here
        order = np.argsort(rig.landmark_ids)
        ids = rig.landmark_ids[order]
        prior_sig = np.array([rig.landmarks[i].position_sigma_m for i in order], dtype=np.float64)
        pos = np.array([np.asarray(values.atPoint3(k), dtype=np.float64) for k in landmark_keys]).reshape(-1, 3)
        lsig = np.repeat(prior_sig[:, None], 3, axis=1)
        if marginals is not None:
            lsig = np.array([np.sqrt(np.diag(cov(k, 3))) for k in landmark_keys]).reshape(-1, 3)
            if np.any(lsig.max(axis=1) < OBSERVED_RATIO * prior_sig):
                observed.append("landmarks")
        return Calibration(
            version=version, t_s=t_s, camera=camera, R_CB=R_CB, t_CB=t_CB, time_offset_s=offset,
            gravity_direction_L=np.array(rig.imu.gravity_direction_L, dtype=np.float64),
            landmark_ids=ids, landmark_positions=pos, sigma=Uncertainty(**sig), landmark_sigma_m=lsig,
            observed=tuple(observed),
        )


# ----------------------------------------------------------------------------------------------
def pixel_velocities(times: list[float], rows: list[tuple[np.ndarray, np.ndarray]],
                     max_dt_s: float = CLOCK_MAX_DT_S) -> list[np.ndarray]:
    """Per keyframe, the (N, 2) pixel velocity (px/s) of each of its centroids from the same
    landmark's centroid in the neighbouring keyframes (central difference when both are within
    ``max_dt_s``, one-sided when one is, NaN when neither).

    Args:
        times: keyframe times (s, increasing); rows: per keyframe ``(ids (N,), z (N, 2))``.
    """
    index = [{int(i): n for n, i in enumerate(ids.tolist())} for ids, _ in rows]
    out = []
    for k, (ids, z) in enumerate(rows):
        v = np.full(z.shape, np.nan)
        for n, i in enumerate(ids.tolist()):
            a = b = None
            if k > 0 and times[k] - times[k - 1] <= max_dt_s and i in index[k - 1]:
                a = (times[k - 1], rows[k - 1][1][index[k - 1][i]])
            if k + 1 < len(rows) and times[k + 1] - times[k] <= max_dt_s and i in index[k + 1]:
                b = (times[k + 1], rows[k + 1][1][index[k + 1][i]])
            lo = a if a is not None else (times[k], z[n])
            hi = b if b is not None else (times[k], z[n])
            if hi[0] > lo[0]:
                v[n] = (hi[1] - lo[1]) / (hi[0] - lo[0])
        out.append(v)
    return out


def clock_error(z: np.ndarray, zdot: np.ndarray, pose: gtsam.Pose3, T_BC: gtsam.Pose3, point: np.ndarray, Kc,
                delta: float, camera_cls=gtsam.PinholeCameraCal3_S2, jacobians: bool = False):
    """The clock-shifted projection residual ``π(K, T_LB T_BC, p) - (z + δ ż)`` (2,) and, with
    ``jacobians``, its Jacobians ``(J_pose 2x6, J_T_BC 2x6, J_point 2x3, J_K 2xdim(K), J_δ 2x1)``
    in GTSAM's tangent conventions (right perturbations of the poses).

    Derivation: the camera pose is ``T_LC = T_LB T_BC`` (``d T_LC = Ad(T_BC)^-1 dT_LB + dT_BC``,
    GTSAM's ``compose`` Jacobians), projected with ``PinholeCamera.project``'s analytic
    Jacobians (camera pose, point, calibration), the two chained; the shift ``δ ż`` is linear in
    ``δ`` with ``ż`` a constant measurement, so ``∂r/∂δ = -ż``.
    """
    if not jacobians:
        cam = camera_cls(pose.compose(T_BC), Kc)
        return np.asarray(cam.project(point), dtype=np.float64) - z - delta * zdot
    H1 = np.zeros((6, 6), order="F")
    H2 = np.zeros((6, 6), order="F")
    T_LC = pose.compose(T_BC, H1, H2)
    Dpose = np.zeros((2, 6), order="F")
    Dpoint = np.zeros((2, 3), order="F")
    Dcal = np.zeros((2, Kc.dim()), order="F")
    uv = camera_cls(T_LC, Kc).project(point, Dpose, Dpoint, Dcal)
    r = np.asarray(uv, dtype=np.float64) - z - delta * zdot
    return r, (Dpose @ H1, Dpose @ H2, Dpoint.copy(), Dcal.copy(), -np.asarray(zdot, dtype=np.float64).reshape(2, 1))


def clock_factor(z: np.ndarray, zdot: np.ndarray, noise, pose_key: int, point_key: int, T_BC, Kc, delta_key: int | None,
                 camera_cls=gtsam.PinholeCameraCal3_S2) -> gtsam.CustomFactor:
    """A ``CustomFactor`` for :func:`clock_error`: keys pose, point, then ``T_BC`` if it is a key
    (else the given ``Pose3``), ``K`` if it is a key (else the given calibration), ``δ`` if
    ``delta_key`` (else 0)."""
    z = np.asarray(z, dtype=np.float64).copy()
    zdot = np.asarray(zdot, dtype=np.float64).copy()
    keys = [pose_key, point_key]
    e_var, k_var = not isinstance(T_BC, gtsam.Pose3), not isinstance(Kc, (gtsam.Cal3_S2, gtsam.Cal3DS2))
    if e_var:
        keys.append(T_BC)
    if k_var:
        keys.append(Kc)
    if delta_key is not None:
        keys.append(delta_key)
    distorted = camera_cls is gtsam.PinholeCameraCal3DS2

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        ks = this.keys()
        n = 2
        T = v.atPose3(ks[n]) if e_var else T_BC
        n += e_var
        Kv = (v.atCal3DS2(ks[n]) if distorted else v.atCal3_S2(ks[n])) if k_var else Kc
        n += k_var
        d = float(v.atVector(ks[n])[0]) if delta_key is not None else 0.0
        pose, point = v.atPose3(ks[0]), v.atPoint3(ks[1])
        if H is None:
            return clock_error(z, zdot, pose, T, point, Kv, d, camera_cls)
        r, (Jp, Je, Jl, Jk, Jd) = clock_error(z, zdot, pose, T, point, Kv, d, camera_cls, jacobians=True)
        H[0], H[1] = Jp, Jl
        n = 2
        if e_var:
            H[n] = Je
            n += 1
        if k_var:
            H[n] = Jk
            n += 1
        if delta_key is not None:
            H[n] = Jd
        return r

    return gtsam.CustomFactor(noise, keys, error)


# ----------------------------------------------------------------------------------------------
def align_points(src: np.ndarray, dst: np.ndarray, *, scale: bool = True,
                 yaw_only: bool = False) -> tuple[float, np.ndarray, np.ndarray]:
    """The transform ``x -> s R x + t`` that best maps the points ``src`` onto ``dst`` (N, 3) in
    least squares (Umeyama; equal weights): ``(s, R, t)``. ``scale``: a similarity (else rigid,
    ``s = 1``); ``yaw_only``: ``R`` a rotation about z only -- when gravity's direction in L is
    known the IMU fixes the map frame's roll and pitch, and only yaw, translation (and scale)
    come from the survey.

    What it is for: the survey's frame error is the transform aligning the true LEDs with the
    surveyed ones; an estimator that learns the map's shape perfectly still places the map (and
    the trajectory with it) by that transform, the floor of its error."""
    a, b = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 3:
        raise ValueError(f"align_points: expected two (N>=3, 3) arrays, got {a.shape} and {b.shape}")
    ca, cb = a.mean(0), b.mean(0)
    A, Bm = a - ca, b - cb
    if yaw_only:
        H = A[:, :2].T @ Bm[:, :2]
        ang = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
        c, s_ = math.cos(ang), math.sin(ang)
        R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    else:
        U, _, Vt = np.linalg.svd(Bm.T @ A)
        d = np.sign(np.linalg.det(U @ Vt))
        R = U @ np.diag([1.0, 1.0, d]) @ Vt
    RA = A @ R.T
    s = float(np.sum(RA * Bm) / np.sum(RA * RA)) if scale else 1.0
    return s, R, cb - s * R @ ca


def map_shape_error(points: np.ndarray, truth: np.ndarray) -> float:
    """RMS (m, per coordinate) of the map ``points`` against ``truth`` (N, 3) after the best
    similarity (:func:`align_points`): the error of the map's shape, which a flight can learn,
    without its gauge, which it cannot."""
    s, R, t = align_points(points, truth, scale=True)
    return float(np.sqrt(np.mean((np.asarray(points, np.float64) @ R.T * s + t - truth) ** 2)))
