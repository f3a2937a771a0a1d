"""Translation decoupled Kalman filter, TDKF (paper §IV-B, eq. (17)).

(Equation numbers count the paper source: the TDKF model is the one labelled
``equation:predicted_state``.)

State, per axis of L: position ``t``, velocity ``v`` and accelerometer bias ``a_b`` (the
residual acceleration error after rotation into L: IMU bias, tilt error times gravity). The
9-vector is stacked by quantity, ``x = [t_x t_y t_z, v_x v_y v_z, b_x b_y b_z]``, so the
paper's observation matrix ``H = [I_3 0_3x6]`` holds unchanged. Prediction is per axis (the
block structure ``F = F_1 ⊗ I_3``); the update uses the full 3 x 3 PnP covariance, so the
axes couple there -- this is one 9-state filter, not three.

Prediction model, derived. With the measured kinematic acceleration ``u = a_true + a_b``
(from :meth:`backend.madgwick.Madgwick.accel_L`), held constant over the step,

    t+ = t + v dt + ½ dt² (u - a_b)
    v+ = v + dt (u - a_b)
    a_b+ = a_b

    F_1 = [[1, dt, -dt²/2],        B_1 = [dt²/2,
           [0,  1, -dt   ],               dt,
           [0,  0,  1    ]]               0    ]

The paper's eq. (17) prints ``Δt²`` in the (1,3) entry of F and the first entry of B where
``½Δt²`` belongs (integrating a constant acceleration twice gives ½ a dt²); with ``Δt²`` a
constant acceleration would move the filter twice as far as the body.

Process noise, from the continuous model ``ṫ = v``, ``v̇ = u - a_b - w_a``, ``ȧ_b = w_b``
with white ``w_a`` (PSD ``q_a = accel_noise_density²``) and ``w_b`` (PSD
``q_b = accel_bias_random_walk²``), discretised exactly (``Q = ∫ Φ(s) G Q_c Gᵀ Φ(s)ᵀ ds``):

    Q_1 = q_a [[dt³/3, dt²/2, 0], [dt²/2, dt, 0], [0, 0, 0]]
        + q_b [[dt⁵/20, dt⁴/8, -dt³/6], [dt⁴/8, dt³/3, -dt²/2], [-dt³/6, -dt²/2, dt]]

``accel_noise_density`` should cover what ``u`` really carries, not only the sensor's datasheet
density: the Madgwick tilt error (0.3° of tilt is 0.05 m/s² of horizontal acceleration) and
vibration; a changing tilt error also drifts ``a_b`` faster than the IMU bias does.

Input timing: ``u`` is held over the step, so the step from ``t_k`` to ``t_k+1`` should get
the acceleration at mid-step, e.g. the mean of the two samples; holding the sample at ``t_k``
lags the state by ``dt/2`` (1 cm at 4 m/s and 200 Hz -- more than the filter's own error).
"""

from __future__ import annotations

import math

import numpy as np

from nvbm.messages.checks import require_positive

__all__ = ["Tdkf", "CHI2_3DOF_999", "tdkf_matrices"]

#: 99.9 % quantile of chi-square with 3 degrees of freedom: the default innovation gate.
CHI2_3DOF_999 = 16.266


def tdkf_matrices(dt_s: float, accel_noise_density: float, accel_bias_random_walk: float):
    """Per-axis ``(F_1, B_1, Q_1)`` (3x3, 3, 3x3) for a step of ``dt_s`` seconds (see module doc)."""
    dt = float(dt_s)
    dt2, dt3 = dt * dt, dt * dt * dt
    F1 = np.array([[1.0, dt, -0.5 * dt2], [0.0, 1.0, -dt], [0.0, 0.0, 1.0]])
    B1 = np.array([0.5 * dt2, dt, 0.0])
    qa, qb = accel_noise_density**2, accel_bias_random_walk**2
    Q1 = qa * np.array([[dt3 / 3, dt2 / 2, 0.0], [dt2 / 2, dt, 0.0], [0.0, 0.0, 0.0]]) + qb * np.array(
        [[dt3 * dt2 / 20, dt2 * dt2 / 8, -dt3 / 6], [dt2 * dt2 / 8, dt3 / 3, -dt2 / 2], [-dt3 / 6, -dt2 / 2, dt]]
    )
    return F1, B1, Q1


class Tdkf:
    """Position/velocity/acceleration-bias Kalman filter in L.

    Args:
        accel_noise_density: white-noise density of the L-frame acceleration input, m/s²/√Hz.
        accel_bias_random_walk: random-walk density of the bias, m/s³/√Hz.
        x0: (9,) initial state ``[t, v, a_b]`` (default zeros).
        P0: (9, 9) initial covariance (default ``diag(100 m², 25 (m/s)², 0.25 (m/s²)²)`` per
            axis, wide enough for the first PnP fixes to pass the gate on a moving UAV).
        max_rejects_in_row: after this many consecutive gated-out fixes the filter is taken to
            have diverged (or the scene to have jumped): the next fix restarts it at that fix
            (velocity and bias kept, ``P0`` blocks restored, position covariance = ``R_meas``).
            ``None`` never restarts.
    """

    def __init__(
        self,
        *,
        accel_noise_density: float,
        accel_bias_random_walk: float,
        x0: np.ndarray | None = None,
        P0: np.ndarray | None = None,
        max_rejects_in_row: int | None = 20,
    ):
        require_positive("Tdkf", accel_noise_density=accel_noise_density,
                         accel_bias_random_walk=accel_bias_random_walk)
        if max_rejects_in_row is not None and (
            isinstance(max_rejects_in_row, bool) or not isinstance(max_rejects_in_row, int) or max_rejects_in_row < 1
        ):
            raise ValueError(f"Tdkf: max_rejects_in_row must be an integer >= 1 or None, got {max_rejects_in_row!r}")
        self.max_rejects_in_row = max_rejects_in_row
        self.rejects_in_row = 0  # consecutive fixes gated out
        self.accel_noise_density = float(accel_noise_density)
        self.accel_bias_random_walk = float(accel_bias_random_walk)
        self.H = np.hstack([np.eye(3), np.zeros((3, 6))])  # z = t (paper: H = [I_3 0_3x6])
        x0 = np.zeros(9) if x0 is None else _vec(x0, 9, "x0")
        self._x, self._P = np.zeros(9), self.default_P0()
        self.reset(x0[:3], x0[3:6], P0, accel_bias=x0[6:])
        self._dt_cached: float | None = None
        self.last_nis: float | None = None  # normalised innovation squared of the last update

    @staticmethod
    def default_P0() -> np.ndarray:
        return np.diag(np.repeat([100.0, 25.0, 0.25], 3))

    # ------------------------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """(9,) state ``[t, v, a_b]`` (copy)."""
        return self._x.copy()

    @property
    def P(self) -> np.ndarray:
        """(9, 9) state covariance (copy)."""
        return self._P.copy()

    @property
    def position(self) -> np.ndarray:
        """(3,) body position ``t_LB`` in L, m."""
        return self._x[:3].copy()

    @property
    def velocity(self) -> np.ndarray:
        """(3,) body velocity in L, m/s."""
        return self._x[3:6].copy()

    @property
    def accel_bias(self) -> np.ndarray:
        """(3,) acceleration bias in L, m/s² (subtracted from the input)."""
        return self._x[6:].copy()

    def shift_input(self, delta_u: np.ndarray) -> None:
        """The input ``u`` gains ``delta_u`` (3,) m/s² from now on (e.g. a new gravity vector in
        :meth:`Madgwick.accel_L`): the bias takes it too, so the acceleration the filter believes,
        ``u - a_b``, carries on instead of jumping by ``delta_u``; the data then re-learn the bias."""
        self._x = self._x.copy()
        self._x[6:] += _vec(delta_u, 3, "delta_u")

    def reset(
        self,
        position: np.ndarray,
        velocity: np.ndarray | None = None,
        P: np.ndarray | None = None,
        *,
        accel_bias: np.ndarray | None = None,
    ) -> None:
        """Restart at ``position`` (3,) m, ``velocity`` (3,) m/s (default 0), bias (default 0)
        with covariance ``P`` (9, 9) (default :meth:`default_P0`)."""
        x = np.zeros(9)
        x[:3] = _vec(position, 3, "position")
        if velocity is not None:
            x[3:6] = _vec(velocity, 3, "velocity")
        if accel_bias is not None:
            x[6:] = _vec(accel_bias, 3, "accel_bias")
        if P is None:
            P = self.default_P0()
        else:
            P = np.array(P, dtype=np.float64)
            if P.shape != (9, 9) or not np.all(np.isfinite(P)) or not np.allclose(P, P.T):
                raise ValueError(f"Tdkf: P must be a finite symmetric (9, 9) matrix, got shape {P.shape}")
        self._x, self._P = x, P
        self.rejects_in_row = 0

    # ------------------------------------------------------------------------------------------
    def predict(self, dt_s: float, a_L) -> None:
        """Propagate by ``dt_s`` seconds with the kinematic acceleration ``a_L`` (3,) m/s² in L."""
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"Tdkf.predict: dt_s must be finite and > 0, got {dt_s!r}")
        u = np.asarray(a_L, dtype=np.float64)
        if u.shape != (3,) or not np.all(np.isfinite(u)):
            raise ValueError(f"Tdkf.predict: a_L must be a finite (3,) vector, got {a_L!r}")
        if dt_s != self._dt_cached:  # (IMU time stamps differ in their last bits: most steps get here)
            F1, B1, Q1 = tdkf_matrices(dt_s, self.accel_noise_density, self.accel_bias_random_walk)
            self._F, self._B, self._Q = _kron_I3(F1), B1, _kron_I3(Q1)
            self._dt_cached = dt_s
        x = self._x
        ua = u - x[6:]  # a_true = u - a_b
        # x = F x + B u  (eq. (17) with ½dt²): per axis, the three blocks at once
        self._x = np.concatenate([x[:3] + dt_s * x[3:6] + self._B[0] * ua, x[3:6] + self._B[1] * ua, x[6:]])
        F = self._F
        self._P = F @ self._P @ F.T + self._Q  # P = F P F' + Q

    def update(self, t_meas, R_meas, *, gate_chi2: float | None = CHI2_3DOF_999) -> bool:
        """Correct with a PnP position fix.

        Args:
            t_meas: (3,) measured ``t_LB``, m, or ``None`` (no-op, returns ``False``).
            R_meas: (3, 3) its covariance, m² (``PnpResult.cov_t_LB``).
            gate_chi2: reject the fix when the innovation's Mahalanobis distance squared
                ``yᵀ S⁻¹ y`` exceeds this (χ² with 3 dof; default 99.9 %); ``None`` disables.

        Returns:
            ``True`` if the fix was applied (or restarted the filter), ``False`` if absent or
            gated out.
        """
        if t_meas is None:
            return False
        z = np.asarray(t_meas, dtype=np.float64)
        R = np.asarray(R_meas, dtype=np.float64) if R_meas is not None else None
        if z.shape != (3,) or not np.all(np.isfinite(z)):
            raise ValueError(f"Tdkf.update: t_meas must be a finite (3,) vector, got {t_meas!r}")
        if R is None or R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ValueError(f"Tdkf.update: R_meas must be a finite (3, 3) covariance, got {R_meas!r}")
        P = self._P
        y = z - self._x[:3]  # y = z - H x
        S = P[:3, :3] + R  # S = H P H' + R
        try:
            L = np.linalg.cholesky(0.5 * (S + S.T))
        except np.linalg.LinAlgError:
            raise ValueError("Tdkf.update: innovation covariance is not positive definite (check R_meas)") from None
        w = np.linalg.solve(L, y)
        nis = float(w @ w)  # y' S^-1 y
        self.last_nis = nis
        if gate_chi2 is not None and nis > gate_chi2:
            self.rejects_in_row += 1
            if self.max_rejects_in_row is None or self.rejects_in_row <= self.max_rejects_in_row:
                return False
            P0 = self.default_P0()
            P0[:3, :3] = R
            v, b = self._x[3:6], self._x[6:]
            self.reset(z, v, P0, accel_bias=b)  # restart: the fixes disagree with the state for good
            return True
        self.rejects_in_row = 0
        PHt = P[:, :3]  # P H'
        K = np.linalg.solve(S.T, PHt.T).T  # K = P H' S^-1
        self._x = self._x + K @ y  # x = x + K y
        IKH = np.eye(9)
        IKH[:, :3] -= K
        self._P = IKH @ P @ IKH.T + K @ R @ K.T  # Joseph form: P = (I-KH) P (I-KH)' + K R K'
        return True


_I3_KRON = np.eye(3)[None, :, None, :]


def _kron_I3(A: np.ndarray) -> np.ndarray:
    """``np.kron(A, I_3)`` for a (3, 3) ``A``: the same element products (bit for bit, signed zeros
    too) without ``np.kron``'s generic reshaping (~18 us -> ~2.5 us; two per prediction step)."""
    return (A[:, None, :, None] * _I3_KRON).reshape(9, 9)


def _vec(v, n: int, name: str) -> np.ndarray:
    a = np.array(v, dtype=np.float64).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"Tdkf: {name} must be a finite ({n},) vector, got {v!r}")
    return a
