"""PnP pose of the UAV body from the tracked landmark pixels (paper §IV-B, eqs. (18)-(19)).

The paper solves the perspective-n-point problem with EPnP followed by Gauss-Newton
minimisation of the reprojection error (its eq. (19), label ``equation:epnp_optim``); here
OpenCV provides both that (``method="epnp_lm"``: ``SOLVEPNP_EPNP`` then
``solvePnPRefineLM``) and SQPnP (``method="sqpnp"``, Terzakis & Lourakis 2020, a globally
optimal solver).

Default: ``"sqpnp"``, measured with ``bench/backend_blocks.py`` on this machine (7
non-coplanar LEDs of a 3 m rover, 4-8 m range, 0.3 px noise, 2000 poses):

    ====================  ==========  ===========  ======================  ===============
    method                pos RMS mm  rot RMS deg  solve() us mean (p99)   OpenCV alone us
    ====================  ==========  ===========  ======================  ===============
    sqpnp                 14.0        0.126        97 (267)                18
    epnp_lm               13.8        0.124        190 (379)               92
    EPnP alone            15.8        0.135        --                      37
    ====================  ==========  ===========  ======================  ===============

EPnP + LM is the maximum-likelihood estimate and wins on accuracy by 1.4 % (its covariance is
exactly consistent, mean NEES 5.98 for 6 dof; SQPnP's is 6.13, 2 % optimistic) -- a difference the
TDKF cannot see. SQPnP is globally optimal, so it does not inherit EPnP's weakness on planar
sets: on four near-planar LEDs at 6-8 m (the flip-prone case) it lands on the wrong branch in
4 % of frames against 20 % for EPnP + LM (400 seeded frames, no prior, before the flip
rejection below). It is also twice as fast end to end. Hence the default; ``"epnp_lm"`` stays
as the paper's pipeline and the ML reference.

Frames (DESIGN.md): OpenCV returns the landmark-to-camera transform
``p_C = R_CL p_L + t_CL``; with the extrinsic ``p_C = R_CB p_B + t_CB`` the body pose is

    R_LB = R_CL^T R_CB,        t_LB = R_CL^T (t_CB - t_CL)

(``t_LB`` is the IMU origin in L: the camera-IMU lever arm is applied, not dropped).

Covariance: the reprojection Jacobian ``J`` (2N x 6) is taken directly with respect to the
body pose -- a left rotation perturbation ``δθ`` in L and the position ``t_LB`` -- so that
``cov = (J^T J)^-1 σ²`` needs no further mapping (the lever arm is inside ``J``). With
``use_landmark_sigma`` the per-point pixel covariance also carries the rig's landmark position
uncertainty, and the sandwich form ``H^-1 (Σ J_i^T S_i J_i) H^-1`` (``H = J^T J``) gives the
covariance of the unweighted least-squares estimate actually computed. Roll and pitch errors
couple into position at range (a tilt of the line of sight moves the position sideways): that
correlation is kept in the full ``cov_pose`` and in ``cov_t_LB``; feed the filter the full
matrix, never an isotropic one.

Flip ambiguity (paper Fig. 9): with a (near-)planar visible constellation the reprojection
error has two minima, mirror images in tilt. Candidates are gathered from
``cv2.solvePnPGeneric`` (the chosen method), a ``solvePnPRefineLM`` started at the prior pose
(the previous or the predicted pose), and -- for near-planar point sets -- both IPPE solutions
of the points projected onto their best plane, refined on the real points. The candidate kept
minimises ``χ²_reproj + χ²_prior``; a candidate outside the prior gate, with points behind the
camera, or with RMS reprojection error over ``max_reproj_px`` is never returned. Without a
prior, two distinct candidates whose reprojection χ² differ by less than ``ambiguity_chi2``
make the frame ambiguous: it is rejected (``None``) when ``reject_ambiguous``, so that a filter
is never initialised on the wrong branch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from nvbm.messages.checks import require_positive
from nvbm.messages.rig import Rig

from .geometry import cov_rpy_from_cov_rot, quat_xyzw_from_R, rotation_angle, yaw_from_R

__all__ = ["PnpResult", "PnpSolver", "PNP_METHODS"]

PNP_METHODS = ("sqpnp", "epnp_lm")

_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


@dataclass(frozen=True)
class PnpResult:
    """One PnP solution.

    Attributes:
        R_LB: (3, 3) body orientation in L.
        t_LB: (3,) body (IMU) position in L, metres.
        R_CL, t_CL: landmark-to-camera extrinsic as OpenCV gives it (``p_C = R_CL p_L + t_CL``).
        cov_t_LB: (3, 3) m², covariance of ``t_LB`` (marginal of ``cov_pose``).
        cov_rot: (3, 3) rad², covariance of the left rotation perturbation in L
            (``R_LB = exp([δθ]x) R̂_LB``); see :attr:`cov_rpy` for roll/pitch/yaw.
        cov_pose: (6, 6), joint covariance of ``[δθ_L, t_LB]`` (rad, m).
        rms_reproj_px: RMS over the points of the reprojection error norm, pixels.
        n_points: number of landmarks used.
        method: solver that produced the initial candidate ("sqpnp", "epnp_lm") or the
            source of the kept candidate ("prior_lm", "ippe_lm").
        ambiguous: a distinct second candidate explained the pixels about as well.
    """

    R_LB: np.ndarray
    t_LB: np.ndarray
    R_CL: np.ndarray
    t_CL: np.ndarray
    cov_t_LB: np.ndarray
    cov_rot: np.ndarray
    cov_pose: np.ndarray
    rms_reproj_px: float
    n_points: int
    method: str
    ambiguous: bool = False

    @property
    def q_xyzw(self) -> np.ndarray:
        """(4,) orientation ``R_LB`` as a quaternion, scalar last."""
        return quat_xyzw_from_R(self.R_LB)

    @property
    def yaw_rad(self) -> float:
        """ZYX yaw of ``R_LB`` (rad, [-pi, pi]): what the Madgwick filter takes."""
        return yaw_from_R(self.R_LB)

    @property
    def cov_rpy(self) -> np.ndarray:
        """(3, 3) rad², covariance of ZYX ``[roll, pitch, yaw]``."""
        return cov_rpy_from_cov_rot(self.R_LB, self.cov_rot)

    @property
    def yaw_var_rad2(self) -> float:
        """Variance of :attr:`yaw_rad`, rad²."""
        return float(self.cov_rpy[2, 2])


@dataclass(frozen=True)
class _Candidate:
    R_CL: np.ndarray
    t_CL: np.ndarray
    R_LB: np.ndarray
    t_LB: np.ndarray
    rms_px: float
    chi2: float  # sum of squared reprojection errors / sigma_px^2
    source: str


class PnpSolver:
    """PnP on undistorted landmark pixels, returning the body pose ``T_LB`` with covariance.

    Args:
        rig: camera intrinsics ``K`` (the pixels given to :meth:`solve` must already be
            undistorted to this pinhole model), extrinsic ``R_CB``/``t_CB`` and landmark map.
        method: "sqpnp" (default, see the module docstring) or "epnp_lm" (the paper's).
        sigma_px: standard deviation of the pixel noise of one coordinate, pixels.
        max_reproj_px: a solution with a larger RMS reprojection error is rejected.
        min_points: fewer visible known landmarks give ``None`` (at least 4).
        use_landmark_sigma: add each landmark's ``position_sigma_m`` to its pixel covariance.
        prior_sigma_rot_deg, prior_sigma_t_m: spread of the prior pose, used to rank the
            candidates (``χ²_prior = (Δθ/σ_θ)² + (|Δt|/σ_t)²``).
        prior_gate_chi2: candidates with a larger ``χ²_prior`` are never returned.
        planar_ratio: point sets whose smallest/largest principal spread is under this are
            treated as near-planar (flip-prone) and get the two IPPE candidates.
        ambiguity_chi2: two candidates more than 5° apart whose reprojection χ² differ by less
            than this are ambiguous.
        reject_ambiguous: return ``None`` for an ambiguous frame solved without a prior.
    """

    def __init__(
        self,
        rig: Rig,
        *,
        method: str = "sqpnp",
        sigma_px: float = 0.5,
        max_reproj_px: float = 3.0,
        min_points: int = 4,
        use_landmark_sigma: bool = True,
        prior_sigma_rot_deg: float = 3.0,
        prior_sigma_t_m: float = 0.2,
        prior_gate_chi2: float = 25.0,
        planar_ratio: float = 0.1,
        ambiguity_chi2: float = 9.0,
        reject_ambiguous: bool = True,
    ):
        if method not in PNP_METHODS:
            raise ValueError(f"PnpSolver: method must be one of {PNP_METHODS}, got {method!r}")
        require_positive("PnpSolver", sigma_px=sigma_px, max_reproj_px=max_reproj_px,
                         prior_sigma_rot_deg=prior_sigma_rot_deg, prior_sigma_t_m=prior_sigma_t_m,
                         prior_gate_chi2=prior_gate_chi2, ambiguity_chi2=ambiguity_chi2)
        if not (0.0 <= planar_ratio < 1.0):
            raise ValueError(f"PnpSolver: planar_ratio must be in [0, 1), got {planar_ratio!r}")
        if isinstance(min_points, bool) or not isinstance(min_points, int) or min_points < 4:
            raise ValueError(f"PnpSolver: min_points must be an integer >= 4, got {min_points!r}")
        self.method = method
        self.sigma_px = float(sigma_px)
        self.max_reproj_px = float(max_reproj_px)
        self.min_points = min_points
        self.use_landmark_sigma = bool(use_landmark_sigma)
        self.prior_sigma_rot = math.radians(prior_sigma_rot_deg)
        self.prior_sigma_t = float(prior_sigma_t_m)
        self.prior_gate_chi2 = float(prior_gate_chi2)
        self.planar_ratio = float(planar_ratio)
        self.ambiguity_chi2 = float(ambiguity_chi2)
        self.reject_ambiguous = bool(reject_ambiguous)

        cam = rig.camera
        self.K = np.ascontiguousarray(cam.K, dtype=np.float64)
        self._f = np.array([cam.fx, cam.fy])
        self._c = np.array([cam.cx, cam.cy])
        self.R_CB = np.asarray(rig.camera_imu.R_CB, dtype=np.float64)
        self.t_CB = np.asarray(rig.camera_imu.t_CB, dtype=np.float64)
        ids = rig.landmark_ids
        order = np.argsort(ids)
        self._ids_sorted = ids[order]
        self._pos_sorted = np.ascontiguousarray(rig.landmark_positions[order])
        self._sigma_sorted = np.array([rig.landmarks[i].position_sigma_m for i in order])
        self._cache: dict[bytes, tuple[np.ndarray, np.ndarray, bool]] = {}

    # ------------------------------------------------------------------------------------------
    def body_from_camera(self, R_CL: np.ndarray, t_CL: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Landmark-to-camera extrinsic -> body pose ``(R_LB, t_LB)`` (lever arm applied)."""
        R_LC = R_CL.T
        return R_LC @ self.R_CB, R_LC @ (self.t_CB - t_CL)  # R_LB = R_LC R_CB; t_LB = R_LC (t_CB - t_CL)

    def camera_from_body(self, R_LB: np.ndarray, t_LB: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body pose -> landmark-to-camera extrinsic ``(R_CL, t_CL)``."""
        R_CL = self.R_CB @ R_LB.T
        return R_CL, self.t_CB - R_CL @ t_LB

    def project(self, ids: np.ndarray, R_LB: np.ndarray, t_LB: np.ndarray) -> np.ndarray:
        """Pinhole pixels (N, 2) of landmarks ``ids`` seen from body pose ``T_LB``."""
        P = self._pos_sorted[self._lookup(np.asarray(ids))]
        R_CL, t_CL = self.camera_from_body(R_LB, t_LB)
        pc = P @ R_CL.T + t_CL
        return pc[:, :2] / pc[:, 2:3] * self._f + self._c

    # ------------------------------------------------------------------------------------------
    def solve(
        self,
        ids: np.ndarray,
        uv_undistorted: np.ndarray,
        prior: PnpResult | tuple[np.ndarray, np.ndarray] | None = None,
    ) -> PnpResult | None:
        """Body pose from landmark ``ids`` (N,) int and their undistorted pixels (N, 2).

        Args:
            ids: landmark ids of the rig (unknown or repeated ids are a ``ValueError``).
            uv_undistorted: (N, 2) pixel coordinates for the pinhole ``K`` (any real dtype;
                converted to float64 for OpenCV).
            prior: the previous :class:`PnpResult` or a predicted pose ``(R_LB, t_LB)``; it
                decides between flip-ambiguous candidates and gates the result.

        Returns:
            A :class:`PnpResult`, or ``None`` for fewer than ``min_points`` landmarks, no
            candidate in front of the camera with RMS error <= ``max_reproj_px``, none
            consistent with the prior, or an ambiguous frame without a prior.
        """
        ids = np.asarray(ids)
        uv = np.asarray(uv_undistorted)
        if ids.ndim != 1 or ids.dtype.kind not in "iu":
            raise ValueError(f"PnpSolver.solve: ids must be a 1-D integer array, got {ids.dtype} {ids.shape}")
        n = ids.shape[0]
        if uv.shape != (n, 2) or uv.dtype.kind not in "iuf":
            raise ValueError(f"PnpSolver.solve: uv_undistorted must be ({n}, 2) numbers, got {uv.dtype} {uv.shape}")
        img = np.ascontiguousarray(uv, dtype=np.float64)
        if not math.isfinite(float(img.sum())):
            raise ValueError("PnpSolver.solve: uv_undistorted contains NaN or inf")
        idx, obj, near_planar = self._points(ids)
        if n < self.min_points:
            return None
        prior_pose = _prior_pose(prior)

        cands = [c for c in self._method_candidates(obj, img) if c is not None]
        if prior_pose is not None:
            if near_planar or not any(self._prior_chi2(c, prior_pose) <= self.prior_gate_chi2 for c in cands):
                R_CL0, t_CL0 = self.camera_from_body(*prior_pose)
                cands.append(self._refine(obj, img, cv2.Rodrigues(R_CL0)[0], t_CL0.reshape(3, 1), "prior_lm"))
        elif near_planar:
            cands += self._ippe_candidates(obj, img)
        cands = [c for c in cands if c is not None and c.rms_px <= self.max_reproj_px]
        if not cands:
            return None

        if prior_pose is not None:
            prior_chi2 = np.array([self._prior_chi2(c, prior_pose) for c in cands])
            score = np.array([c.chi2 for c in cands]) + prior_chi2
            score[prior_chi2 > self.prior_gate_chi2] = np.inf
            if not np.isfinite(score).any():
                return None
            best = cands[int(np.argmin(score))]
        else:
            best = min(cands, key=lambda c: c.chi2)
        ambiguous = any(
            c is not best
            and c.chi2 - best.chi2 < self.ambiguity_chi2
            and rotation_angle(c.R_LB, best.R_LB) > math.radians(5.0)
            for c in cands
        )
        if ambiguous and prior_pose is None and self.reject_ambiguous:
            return None

        cov = self._covariance(obj, idx, best)
        if cov is None:
            return None
        return PnpResult(
            R_LB=best.R_LB,
            t_LB=best.t_LB,
            R_CL=best.R_CL,
            t_CL=best.t_CL,
            cov_t_LB=cov[3:, 3:].copy(),
            cov_rot=cov[:3, :3].copy(),
            cov_pose=cov,
            rms_reproj_px=best.rms_px,
            n_points=n,
            method=best.source,
            ambiguous=ambiguous,
        )

    # ------------------------------------------------------------------------------------------
    def _points(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """Rig indices, contiguous (N, 3) positions and near-planarity of a visible id set (cached:
        the same set is seen frame after frame)."""
        key = ids.astype(np.int64, copy=False).tobytes()
        hit = self._cache.get(key)
        if hit is None:
            idx = self._lookup(ids)
            obj = np.ascontiguousarray(self._pos_sorted[idx])
            planar = self._near_planar(obj) if ids.size >= 3 else False
            if len(self._cache) >= 1024:
                self._cache.clear()
            hit = self._cache[key] = (idx, obj, planar)
        return hit

    def _lookup(self, ids: np.ndarray) -> np.ndarray:
        pos = np.searchsorted(self._ids_sorted, ids)
        pos_c = np.minimum(pos, self._ids_sorted.size - 1)
        bad = self._ids_sorted[pos_c] != ids
        if bad.any():
            raise ValueError(f"PnpSolver: landmark id {ids[bad][0]} is not in the rig (ids {self._ids_sorted.tolist()})")
        if np.unique(ids).size != ids.size:
            raise ValueError(f"PnpSolver: repeated landmark ids in {ids.tolist()}")
        return pos_c

    def _near_planar(self, obj: np.ndarray) -> bool:
        s = np.linalg.svd(obj - obj.mean(axis=0), compute_uv=False)
        return bool(s[2] <= self.planar_ratio * s[0])

    def _method_candidates(self, obj: np.ndarray, img: np.ndarray) -> list[_Candidate | None]:
        flag = cv2.SOLVEPNP_SQPNP if self.method == "sqpnp" else cv2.SOLVEPNP_EPNP
        try:
            _, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, self.K, None, flags=flag)
        except cv2.error:
            return []
        if self.method == "sqpnp":
            return [self._evaluate(obj, img, rv, tv, "sqpnp") for rv, tv in zip(rvecs, tvecs)]
        return [self._refine(obj, img, rv, tv, "epnp_lm") for rv, tv in zip(rvecs, tvecs)]

    def _ippe_candidates(self, obj: np.ndarray, img: np.ndarray) -> list[_Candidate | None]:
        # Both planar (IPPE) branches of the best-fit plane, polished on the true points.
        c = obj.mean(axis=0)
        normal = np.linalg.svd(obj - c)[2][2]
        flat = np.ascontiguousarray(obj - np.outer((obj - c) @ normal, normal))
        try:
            _, rvecs, tvecs, _ = cv2.solvePnPGeneric(flat, img, self.K, None, flags=cv2.SOLVEPNP_IPPE)
        except cv2.error:
            return []
        return [self._refine(obj, img, rv, tv, "ippe_lm") for rv, tv in zip(rvecs, tvecs)]

    def _refine(self, obj, img, rvec, tvec, source: str) -> _Candidate | None:
        try:
            rvec, tvec = cv2.solvePnPRefineLM(obj, img, self.K, None, rvec.copy(), tvec.copy())
        except cv2.error:
            return None
        return self._evaluate(obj, img, rvec, tvec, source)

    def _evaluate(self, obj, img, rvec, tvec, source: str) -> _Candidate | None:
        if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            return None
        R_CL = cv2.Rodrigues(rvec)[0]
        t_CL = tvec.reshape(3).astype(np.float64)
        pc = obj @ R_CL.T + t_CL
        if pc[:, 2].min() <= 0.0:  # a landmark behind the camera: nonsense pose
            return None
        r = (pc[:, :2] / pc[:, 2:3] * self._f + self._c - img).ravel()
        ss = float(r @ r)
        R_LB, t_LB = self.body_from_camera(R_CL, t_CL)
        return _Candidate(R_CL, t_CL, R_LB, t_LB, math.sqrt(ss / obj.shape[0]), ss / self.sigma_px**2, source)

    def _prior_chi2(self, c: _Candidate, prior: tuple[np.ndarray, np.ndarray]) -> float:
        dth = rotation_angle(c.R_LB, prior[0])
        dt = float(np.linalg.norm(c.t_LB - prior[1]))
        return (dth / self.prior_sigma_rot) ** 2 + (dt / self.prior_sigma_t) ** 2

    def _covariance(self, obj: np.ndarray, idx: np.ndarray, c: _Candidate) -> np.ndarray | None:
        """(6, 6) covariance of ``[δθ_L, t_LB]`` from the reprojection Jacobian (sandwich form)."""
        R_CL = c.R_CL
        d = obj - c.t_LB  # (N, 3) landmark relative to body, in L
        pc = obj @ R_CL.T + c.t_CL
        inv_z = 1.0 / pc[:, 2]
        xy = (pc[:, :2] * inv_z[:, None]).T  # (2, N) normalised image coordinates
        # B[k, i] = row k of d(u, v)/d p_L = A_i R_CL, A = [[fx/Z, 0, -fx X/Z²], [0, fy/Z, -fy Y/Z²]]
        B = (self._f[:, None] * inv_z)[:, :, None] * (R_CL[:2, None, :] - xy[:, :, None] * R_CL[2])
        # J_i = A_i [R_CL [d_i]x, -R_CL]: a row b of B_i gives [(b x d_i)^T, -b^T] (left perturbation in L)
        J = np.concatenate([np.einsum("abc,knb,nc->kna", _LEVI_CIVITA, B, d), -B], axis=2)  # (2, N, 6)
        J2 = J.reshape(-1, 6)
        H = J2.T @ J2  # J^T J
        try:
            Hinv = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            return None
        if self.use_landmark_sigma:
            # S_i = σ² I + σ_lm² B_i B_i^T  ->  Σ J_i^T S_i J_i = σ² H + Σ σ_lm² (J_i^T B_i)(J_i^T B_i)^T
            W = np.einsum("kni,knj,n->inj", J, B, self._sigma_sorted[idx]).reshape(6, -1)
            cov = Hinv @ (self.sigma_px**2 * H + W @ W.T) @ Hinv  # H^-1 (Σ J_i^T S_i J_i) H^-1
        else:
            cov = self.sigma_px**2 * Hinv  # (J^T J)^-1 σ²
        cov = 0.5 * (cov + cov.T)
        if not math.isfinite(float(cov.sum())):
            return None
        return cov


def _prior_pose(prior) -> tuple[np.ndarray, np.ndarray] | None:
    if prior is None:
        return None
    if isinstance(prior, PnpResult):
        return prior.R_LB, prior.t_LB
    try:
        R_LB, t_LB = prior
        R_LB = np.asarray(R_LB, dtype=np.float64)
        t_LB = np.asarray(t_LB, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise ValueError("PnpSolver.solve: prior must be a PnpResult or a pair (R_LB (3, 3), t_LB (3,))") from None
    if R_LB.shape != (3, 3) or not (np.all(np.isfinite(R_LB)) and np.all(np.isfinite(t_LB))):
        raise ValueError("PnpSolver.solve: prior must be a PnpResult or a pair (R_LB (3, 3), t_LB (3,))")
    return R_LB, t_LB
