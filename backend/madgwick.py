"""IMU-only Madgwick orientation filter whose yaw is corrected by PnP (paper §IV-B).

Madgwick, "An efficient orientation filter for inertial and inertial/magnetic sensor arrays"
(2010), IMU form (his eqs. (25)-(26), (33), (47)-(48)): the gyro rate is integrated and one
normalised gradient-descent step on the gravity objective corrects roll and pitch,

    q' = ½ q ⊗ (0, ω - b) - β ∇f/|∇f|,      f(q, a) = R(q)^T e_z - a/|a|,
    b' = ζ ω_ε,                              ω_ε = 2 (q* ⊗ ∇f/|∇f|)_vec.

The quaternion is ``R_LB`` (B to L, Hamilton), stored scalar-first internally and exposed as
``q_xyzw``. Gravity carries no heading, so -- as in the paper, in place of the magnetometer --
the PnP yaw corrects the heading: :meth:`update_yaw` rotates the estimate about the L z axis
by ``yaw_gain * weight`` of the wrapped yaw error (a complementary filter that leaves roll and
pitch untouched, since ``Rz(δ) Rz(ψ) Ry(θ) Rx(φ) = Rz(ψ + δ) Ry(θ) Rx(φ)``) and feeds the same
error to the vertical component of the gyro bias (``yaw_bias_gain``: the integral term, which
the gravity gradient cannot observe).

Gyro bias: ζ (``gyro_bias_gain``) is Madgwick's gyro drift compensation for the horizontal
components; :meth:`align_at_rest` seeds bias and roll/pitch from a stationary segment (mean
gyro, mean specific force), which is what makes small ζ usable.

Yaw convention: ZYX yaw of ``R_LB`` (``atan2(R[1,0], R[0,0])``, the heading of body x in L),
wrapped to [-pi, pi); the error in :meth:`update_yaw` is wrapped, so 179° vs -179° is 2°.

Differences from the reference code (``MadgwickAHRS.c`` and ``ahrs.filters.Madgwick``,
which integrate ``q'`` with one Euler step): the gyro part is integrated with the exact
quaternion exponential (exact for a rate constant over the step), the gradient step with
Euler, then the quaternion is renormalised. The maintained libraries ``ahrs`` (same
equations) and ``imufusion`` (x-io Fusion: a revised AHRS with acceleration rejection and
start-up gain ramp) are not installed in this environment, so no side-by-side figures were
measured; the test suite checks the gyro integration against scipy's exact rotation
composition and the closed loop against synthetic ground truth instead. Cost here
(``bench/backend_blocks.py``): 7 µs per :meth:`predict`, 14 µs with :meth:`update_yaw` and
:meth:`accel_L`, against the paper's 1.13 ms (Matlab).

Measured on a synthetic 40 s trajectory (roll/pitch ±15°, yaw ramping through ±180°, a
1°/s gyro bias, 0.5° accelerometer tilt noise, PnP yaw at 100 Hz with 0.3° noise): after
30 s, max roll/pitch error 0.24°, yaw 0.12°, bias learnt to 5e-4 rad/s; with both bias
terms off the same run gives 0.36° and 0.36°.

The hot path is scalar Python on floats: for 4-element quaternions that is several times
faster than numpy calls, and the filter is sequential by nature.
"""

from __future__ import annotations

import math

import numpy as np

from nvbm.messages.checks import require_positive
from nvbm.messages.rotations import R_from_quat_xyzw, quat_xyzw_from_R, quat_xyzw_from_R_3x3

from .geometry import wrap_angle

__all__ = ["Madgwick"]


class Madgwick:
    """Madgwick IMU filter with PnP yaw correction and gyro bias estimation.

    Args:
        beta: gradient-step gain (rad/s): the largest tilt-correction rate is about 2β.
            Madgwick suggests ``sqrt(3/4)`` times the gyro error; 0.05 corrects a 10°
            start-up error in ~2 s and keeps tilt noise from accelerometer noise small.
        yaw_gain: fraction (0, 1] of the yaw error removed per :meth:`update_yaw` at
            ``weight=1`` (0.05 at 100 Hz PnP: time constant 0.2 s).
        gyro_bias_gain: ζ, rad/s², Madgwick's gyro-bias gain (0 disables). The normalised
            gradient makes this a sign-like estimator: the bias moves by at most 2ζ rad/s per
            second, so 0.01 learns a 1°/s bias in a few seconds.
        yaw_bias_gain: bias correction per yaw update, (rad/s) per rad of yaw error, along the
            L vertical (0 disables). With ``yaw_gain`` 0.05 at 100 Hz updates the yaw loop has
            ω_n = sqrt(0.01 * 100) = 1 rad/s and is over-damped (no overshoot).
        yaw_bias_window_rad: the bias integrates only yaw errors smaller than this
            (anti-windup: a start-up or re-acquisition error is a heading error, not drift).
        q0_xyzw: initial ``R_LB``; ``None`` aligns roll and pitch to the first accelerometer
            sample (yaw 0) at the first :meth:`predict`.
        gyro_bias0_B: initial gyro bias (3,) rad/s in B.
        gravity_direction_L: (3,) unit direction of gravity in L (``rig.imu.gravity_direction_L``;
            a rover on a slope is not level). The gradient step drives ``R_LB^T (-d)`` toward the
            measured specific force, the start-up alignment and :meth:`accel_L` use it too. The
            default straight down ``(0, 0, -1)`` runs the level form (Madgwick's eq. (25)-(26)),
            bit for bit; another direction runs his general form (eq. (19)-(20) with the
            reference ``-d``). The PnP yaw stays a rotation about L's z (:meth:`update_yaw`): on a
            slope of a few degrees its small share about the horizontal is the gravity
            gradient's to undo, and with the back end's full-attitude correction it is negligible.
    """

    def __init__(
        self,
        *,
        beta: float = 0.05,
        yaw_gain: float = 0.05,
        gyro_bias_gain: float = 0.01,
        yaw_bias_gain: float = 0.01,
        yaw_bias_window_rad: float = 0.1,
        q0_xyzw: np.ndarray | None = None,
        gyro_bias0_B: np.ndarray | None = None,
        gravity_direction_L=(0.0, 0.0, -1.0),
    ):
        for name, v in (("beta", beta), ("gyro_bias_gain", gyro_bias_gain), ("yaw_bias_gain", yaw_bias_gain)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"Madgwick: {name} must be a finite number >= 0, got {v!r}")
        require_positive("Madgwick", yaw_bias_window_rad=yaw_bias_window_rad)
        if not (0.0 <= yaw_gain <= 1.0):
            raise ValueError(f"Madgwick: yaw_gain must be in [0, 1], got {yaw_gain!r}")
        self.beta = float(beta)
        self.yaw_gain = float(yaw_gain)
        self.gyro_bias_gain = float(gyro_bias_gain)
        self.yaw_bias_gain = float(yaw_bias_gain)
        self.yaw_bias_window_rad = float(yaw_bias_window_rad)
        self.set_gravity_direction(gravity_direction_L)
        self._yaw_set = False  # the first yaw update after a (re)start sets the heading
        self._q = (1.0, 0.0, 0.0, 0.0)  # w, x, y, z of R_LB (a new tuple at every change)
        self._R_of: tuple | None = None  # the _q that _R was built from (R_LB's cache)
        self._R: np.ndarray | None = None
        self._b = (0.0, 0.0, 0.0)
        self._aligned = False
        if q0_xyzw is not None:
            self.reset(q0_xyzw, gyro_bias0_B)
        elif gyro_bias0_B is not None:
            self._b = _vec3(gyro_bias0_B, "gyro_bias0_B")

    def set_gravity_direction(self, gravity_direction_L) -> None:
        """The (3,) unit direction of gravity in L that the gradient step pulls toward (the state is kept)."""
        d = np.asarray(gravity_direction_L, dtype=np.float64).reshape(-1)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or abs(float(np.linalg.norm(d)) - 1.0) > 1e-6:
            raise ValueError(f"Madgwick: gravity_direction_L must be a finite unit (3,) vector, got {gravity_direction_L!r}")
        self._level = tuple(d.tolist()) == (0.0, 0.0, -1.0)
        self._up = tuple((-d / np.linalg.norm(d)).tolist())  # the reference direction: specific force at rest
        # scalar-first rotation taking L's z to the up direction (start-up alignment on a slope)
        self._q_up = None if self._level else _q_between((0.0, 0.0, 1.0), self._up)

    # ------------------------------------------------------------------------------------------
    @property
    def q_xyzw(self) -> np.ndarray:
        """(4,) orientation ``R_LB``, Hamilton, scalar last."""
        w, x, y, z = self._q
        return np.array([x, y, z, w])

    @property
    def R_LB(self) -> np.ndarray:
        """(3, 3) rotation B to L (a new array each call)."""
        q = self._q
        if q is not self._R_of:  # built once per orientation (the back end reads it ~4 times a sample)
            w, x, y, z = q
            self._R = R_from_quat_xyzw((x, y, z, w), normalise=False)  # the state is kept unit
            self._R_of = q
        return self._R.copy()

    @property
    def yaw_rad(self) -> float:
        """ZYX yaw of ``R_LB``, rad in [-pi, pi]."""
        w, x, y, z = self._q
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    @property
    def gyro_bias_B(self) -> np.ndarray:
        """(3,) estimated gyro bias in B, rad/s."""
        return np.array(self._b)

    @property
    def aligned(self) -> bool:
        """True once the orientation was set (``q0_xyzw``, :meth:`reset`, or the first accel)."""
        return self._aligned

    def reset(self, q_xyzw: np.ndarray, gyro_bias_B: np.ndarray | None = None) -> None:
        """Set the orientation ``R_LB`` (quaternion ``xyzw``) and optionally the gyro bias."""
        q = np.asarray(q_xyzw, dtype=np.float64).reshape(-1)
        n = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
        if not (math.isfinite(n) and n > 0.5):
            raise ValueError(f"Madgwick.reset: q_xyzw must be a finite quaternion (4,), got {q_xyzw!r}")
        x, y, z, w = (q / n).tolist()
        self._q = (w, x, y, z)
        self._aligned = True
        self._yaw_set = False
        if gyro_bias_B is not None:
            self._b = _vec3(gyro_bias_B, "gyro_bias_B")

    def align_at_rest(self, gyro_B: np.ndarray, accel_B: np.ndarray, yaw_rad: float = 0.0) -> None:
        """Seed bias and attitude from a stationary segment.

        Args:
            gyro_B: (N, 3) rad/s; its mean becomes the gyro bias.
            accel_B: (N, 3) m/s²; its mean gives roll and pitch (specific force points up).
            yaw_rad: heading to start from (e.g. the first PnP yaw).
        """
        g = np.asarray(gyro_B, dtype=np.float64).reshape(-1, 3)
        a = np.asarray(accel_B, dtype=np.float64).reshape(-1, 3)
        if g.shape[0] == 0 or a.shape[0] == 0 or not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
            raise ValueError("Madgwick.align_at_rest: expected non-empty finite (N, 3) gyro and accel")
        self._b = tuple(g.mean(axis=0).tolist())
        self._q = self._aligned_q(*a.mean(axis=0).tolist(), yaw_rad)
        self._aligned = True
        self._yaw_set = False

    # ------------------------------------------------------------------------------------------
    def predict(self, dt_s: float, gyro_B, accel_B=None) -> None:
        """Integrate one IMU sample.

        Args:
            dt_s: time since the previous sample, s (> 0).
            gyro_B: (3,) angular rate in B, rad/s.
            accel_B: (3,) specific force in B, m/s² (any scale: it is normalised); ``None``
                or a zero/non-finite vector skips the gravity correction.
        """
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"Madgwick.predict: dt_s must be finite and > 0, got {dt_s!r}")
        gx, gy, gz = gyro_B
        if not math.isfinite(gx + gy + gz):
            raise ValueError(f"Madgwick.predict: gyro_B must be finite, got {gyro_B!r}")
        if accel_B is not None:
            ax, ay, az = accel_B
            an = math.sqrt(ax * ax + ay * ay + az * az)
            if not (an > 0.0 and math.isfinite(an)):
                accel_B = None
        if not self._aligned:
            if accel_B is None:
                return  # nothing to align to yet
            self._q = self._aligned_q(ax, ay, az, 0.0)
            self._aligned = True
        bx, by, bz = self._b
        gx, gy, gz = gx - bx, gy - by, gz - bz
        w, x, y, z = self._q

        # q <- q ⊗ exp(½ ω dt): exact gyro integration over the step (Madgwick eq. (12)-(13))
        half = 0.5 * dt_s
        rx, ry, rz = gx * half, gy * half, gz * half
        ang = math.sqrt(rx * rx + ry * ry + rz * rz)
        if ang > 1e-12:
            c, s = math.cos(ang), math.sin(ang) / ang
        else:
            c, s = 1.0 - 0.5 * ang * ang, 1.0
        rx, ry, rz = rx * s, ry * s, rz * s
        w, x, y, z = (
            w * c - x * rx - y * ry - z * rz,
            w * rx + x * c + y * rz - z * ry,
            w * ry - x * rz + y * c + z * rx,
            w * rz + x * ry - y * rx + z * c,
        )

        if accel_B is not None:
            ax, ay, az = ax / an, ay / an, az / an
            if self._level:
                # f = R(q)^T e_z - a  (Madgwick eq. (25) with d = e_z), J^T f (eq. (26)-(27))
                f1 = 2.0 * (x * z - w * y) - ax
                f2 = 2.0 * (w * x + y * z) - ay
                f3 = 1.0 - 2.0 * (x * x + y * y) - az
                s0 = -2.0 * y * f1 + 2.0 * x * f2
                s1 = 2.0 * z * f1 + 2.0 * w * f2 - 4.0 * x * f3
                s2 = -2.0 * w * f1 + 2.0 * z * f2 - 4.0 * y * f3
                s3 = 2.0 * x * f1 + 2.0 * y * f2
            else:
                # f = R(q)^T d - a with the up direction d (eq. (19)), J^T f (eq. (20))
                dx, dy, dz = self._up
                f1 = 2.0 * (dx * (0.5 - y * y - z * z) + dy * (w * z + x * y) + dz * (x * z - w * y)) - ax
                f2 = 2.0 * (dx * (x * y - w * z) + dy * (0.5 - x * x - z * z) + dz * (w * x + y * z)) - ay
                f3 = 2.0 * (dx * (w * y + x * z) + dy * (y * z - w * x) + dz * (0.5 - x * x - y * y)) - az
                s0 = (2.0 * dy * z - 2.0 * dz * y) * f1 + (-2.0 * dx * z + 2.0 * dz * x) * f2 \
                    + (2.0 * dx * y - 2.0 * dy * x) * f3
                s1 = (2.0 * dy * y + 2.0 * dz * z) * f1 + (2.0 * dx * y - 4.0 * dy * x + 2.0 * dz * w) * f2 \
                    + (2.0 * dx * z - 2.0 * dy * w - 4.0 * dz * x) * f3
                s2 = (-4.0 * dx * y + 2.0 * dy * x - 2.0 * dz * w) * f1 + (2.0 * dx * x + 2.0 * dz * z) * f2 \
                    + (2.0 * dx * w + 2.0 * dy * z - 4.0 * dz * y) * f3
                s3 = (-4.0 * dx * z + 2.0 * dy * w + 2.0 * dz * x) * f1 + (-2.0 * dx * w - 4.0 * dy * z + 2.0 * dz * y) * f2 \
                    + (2.0 * dx * x + 2.0 * dy * y) * f3
            sn = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2 + s3 * s3)
            if sn > 1e-12:
                s0, s1, s2, s3 = s0 / sn, s1 / sn, s2 / sn, s3 / sn
                if self.gyro_bias_gain > 0.0:
                    # ω_ε = 2 q* ⊗ ∇f̂ (eq. (47)); b += ζ ω_ε dt (eq. (48))
                    k = 2.0 * self.gyro_bias_gain * dt_s
                    self._b = (
                        bx + k * (w * s1 - x * s0 - y * s3 + z * s2),
                        by + k * (w * s2 + x * s3 - y * s0 - z * s1),
                        bz + k * (w * s3 - x * s2 + y * s1 - z * s0),
                    )
                # q <- q - β ∇f̂ dt (eq. (33), integrated with Euler)
                k = self.beta * dt_s
                w, x, y, z = w - k * s0, x - k * s1, y - k * s2, z - k * s3
        n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        self._q = (w * n, x * n, y * n, z * n)

    def update_yaw(self, yaw_rad: float | None, weight: float = 1.0) -> None:
        """Correct the heading with a PnP yaw (ZYX yaw of ``R_LB``, rad); ``None`` is a no-op.

        ``weight`` in [0, 1] scales both gains (e.g. by the PnP yaw variance relative to a
        nominal one); the error is wrapped to [-pi, pi). The first update after construction,
        :meth:`reset` or :meth:`align_at_rest` sets the heading outright (gyro bias untouched).
        """
        if yaw_rad is None or not self._aligned:
            return
        if not (math.isfinite(yaw_rad) and 0.0 <= weight <= 1.0):
            raise ValueError(f"Madgwick.update_yaw: expected a finite yaw and weight in [0, 1], got {yaw_rad!r}, {weight!r}")
        e = float(wrap_angle(yaw_rad - self.yaw_rad))
        w, x, y, z = self._q
        gain = self.yaw_gain * weight
        if not self._yaw_set:
            gain, self._yaw_set = 1.0, True
        elif self.yaw_bias_gain > 0.0 and abs(e) < self.yaw_bias_window_rad:
            # gyro drift about L z shows as yaw error: b -= k_I e z_B, z_B = R_LB^T e_z
            k = self.yaw_bias_gain * weight * e
            zx, zy, zz = 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)
            bx, by, bz = self._b
            self._b = (bx - k * zx, by - k * zy, bz - k * zz)
        # q <- q_z(k e) ⊗ q: rotate about L z only, roll and pitch unchanged
        half = 0.5 * gain * e
        c, s = math.cos(half), math.sin(half)
        self._q = (c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w)

    def update_orientation(self, R_LB_meas: np.ndarray, gain: float, bias_gain: float = 0.0) -> None:
        """Complementary correction of the whole attitude toward a measured ``R_LB`` (e.g. PnP).

        The paper corrects only the yaw (:meth:`update_yaw`). A quadrotor's specific force is
        along its thrust, not along gravity, so while it accelerates the gravity gradient pulls
        roll and pitch toward the thrust axis; a PnP attitude at a few metres is good to ~0.1°,
        so a small ``gain`` on the full rotation error (``δθ = log(R_meas R̂ᵀ)`` in L, the
        estimate rotated by ``gain δθ``) keeps the tilt honest. ``bias_gain`` feeds the same
        error, in B, to the gyro bias (integral term, (rad/s) per rad).
        """
        R_meas = np.asarray(R_LB_meas, dtype=np.float64).reshape(3, 3)
        if not (0.0 <= gain <= 1.0 and np.all(np.isfinite(R_meas))):
            raise ValueError(f"Madgwick.update_orientation: expected a finite rotation and gain in [0, 1], got {gain!r}")
        if not self._aligned:
            self.reset(quat_xyzw_from_R(R_meas))
            return
        # scalar quaternion algebra (scipy Rotation costs ~50 us per conversion here)
        q_meas = quat_xyzw_from_R_3x3(R_meas)
        mx, my, mz, mw = q_meas if q_meas is not None else quat_xyzw_from_R(R_meas)
        w, x, y, z = self._q
        # q_err = q_meas * conj(q_est): the error rotation expressed in L
        ew = mw * w + mx * x + my * y + mz * z
        ex = -mw * x + mx * w - my * z + mz * y
        ey = -mw * y + mx * z + my * w - mz * x
        ez = -mw * z - mx * y + my * x + mz * w
        if ew < 0.0:
            ew, ex, ey, ez = -ew, -ex, -ey, -ez
        sn = math.sqrt(ex * ex + ey * ey + ez * ez)
        angle = 2.0 * math.atan2(sn, ew)
        k = angle / sn if sn > 1e-12 else 2.0
        dx, dy, dz = k * ex, k * ey, k * ez  # dtheta = log(R_meas R^T), rad, in L
        if bias_gain > 0.0 and angle < self.yaw_bias_window_rad:
            R = self.R_LB
            db = R.T @ np.array([dx, dy, dz]) * bias_gain
            bx, by, bz = self._b
            self._b = (bx - db[0], by - db[1], bz - db[2])
        # q <- exp(gain dtheta / 2) * q
        half = 0.5 * gain * angle
        c = math.cos(half)
        sc = math.sin(half) / angle if angle > 1e-12 else 0.5 * gain
        rx, ry, rz = sc * dx, sc * dy, sc * dz
        nw = c * w - rx * x - ry * y - rz * z
        nx = c * x + rx * w + ry * z - rz * y
        ny = c * y - rx * z + ry * w + rz * x
        nz = c * z + rx * y - ry * x + rz * w
        n = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        self._q = (nw * n, nx * n, ny * n, nz * n)
        self._yaw_set = True

    def accel_L(self, accel_B, gravity) -> np.ndarray:
        """Kinematic acceleration in L, m/s²: ``R_LB f_B + g_L``.

        Args:
            accel_B: (3,) specific force in B, m/s² (reads +g up at rest).
            gravity: ``g_L``, the (3,) gravity vector in L (``rig.imu.gravity_L``), or its
                magnitude (a float: ``g_L = [0, 0, -gravity]``, a level rover).
        """
        a = self.R_LB @ np.asarray(accel_B, dtype=np.float64)
        if isinstance(gravity, (int, float)):
            a[2] -= gravity
        else:
            gx, gy, gz = (float(v) for v in np.asarray(gravity, dtype=np.float64).reshape(3))
            if gx == 0.0 and gy == 0.0:
                a[2] += gz  # level: the same operation as the scalar form
            else:
                a[0] += gx
                a[1] += gy
                a[2] += gz
        return a

    def _aligned_q(self, ax: float, ay: float, az: float, yaw: float) -> tuple[float, float, float, float]:
        """Scalar-first ``R_LB`` whose up direction matches the specific force ``a`` (at rest), yaw
        ``yaw`` about the up direction (about L's z on a level rover)."""
        q = _q_from_accel_yaw(ax, ay, az, yaw)
        if self._q_up is None:
            return q
        return _q_mul(self._q_up, q)


def _vec3(v, name: str) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"Madgwick: {name} must be a finite (3,) vector, got {v!r}")
    return tuple(a.tolist())


def _q_mul(a, b) -> tuple[float, float, float, float]:
    """Hamilton product of scalar-first quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _q_between(u, v) -> tuple[float, float, float, float]:
    """Scalar-first shortest-arc rotation taking unit ``u`` to unit ``v`` (not antiparallel)."""
    ux, uy, uz = u
    vx, vy, vz = v
    cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    w = 1.0 + ux * vx + uy * vy + uz * vz
    if w < 1e-9:
        raise ValueError(f"Madgwick: gravity direction {tuple(-c for c in v)} points up: expected it within 90 deg of -z")
    n = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
    return (w / n, cx / n, cy / n, cz / n)


def _q_from_accel_yaw(ax: float, ay: float, az: float, yaw: float) -> tuple[float, float, float, float]:
    """Scalar-first ``R_LB`` with roll/pitch from the specific force (up) and the given yaw."""
    roll = math.atan2(ay, az)
    pitch = math.atan2(-ax, math.hypot(ay, az))
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    )
