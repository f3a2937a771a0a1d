"""The smoothers on a moving rover: the relative kinematics in GTSAM's preintegration (issue 17).

L (the rover's frame, the landmarks') is not inertial when the rover drives; the smoothers'
state stays the UAV's pose and velocity *relative to L* (``X``: ``T_LB``, ``V``: ``p'`` in L,
``B``: the UAV IMU's biases), so the projection factors, the landmark priors and the output are
unchanged. What changes is what the IMU factor between two keyframes predicts.

Kinematics (derived in :mod:`nvbm.backend.rover`'s docstring). With ``w`` = L's rate relative to
the world in L (``R_LR w_R``, the rover gyro), ``alpha = dw/dt``, ``f_L = R_LR f_R`` (the rover
accelerometer, at ``t_LR`` in L), ``p, v`` B's position and velocity in L and ``r = p - t_LR``::

    dR_LB/dt = R_LB [w_B - R_BL w]x                                   (relative rate in B)
    p''      = R_LB f_B + a_rov,   a_rov = -f_L - alpha x r - w x (w x r) - 2 w x v

Gravity cancels exactly between the two accelerometers (``R_LB f_B - f_L = R_LW (a_B - a_R)``),
so no gravity vector, and no gravity-direction variable (``factors.py``'s ``Unit3`` of the
self-calibration), enters on a moving rover with the rover IMU.

Mapping onto ``PreintegratedCombinedMeasurements`` / ``PreintegratedImuMeasurements``, whose
model is ``R' = R [w - b_g]x``, ``p'' = R (a - b_a) + n_gravity``:

- gyro: the pseudo-measurement ``w_B - R̂_BL(t) w(t)``, with ``R̂_BL(t)`` the linearisation
  point's attitude at the sample (the interval's start state ``R̂_i`` propagated by the same
  pseudo rates within the interval);
- accelerometer: the UAV's own ``f_B``, unchanged: the preintegration rotates it by the factor's
  own ``R_i ΔR_ik``, so ``R_LB f_B`` is exact in the attitude variable, as on a static rover;
- ``n_gravity``: per interval, the mean ``ā`` of ``a_rov`` over it (one params object per IMU
  factor), with ``p, v`` of the linearisation point propagated through the interval by the same
  relative kinematics; ``a_rov - ā`` (the rover term's variation within the interval: the tilt
  of gravity in L changes by metres per second cubed on uneven ground) goes into the accelerometer
  pseudo-measurement, rotated by ``R̂_BL(t)``, so that the position gets its double integral and
  not ``½ ā Δt²`` (5 cm off over 0.5 s on rover-drive without it).

Why not rotate the rover's term into the accelerometer pseudo-measurement (``f_B - R̂_BL a_rov``,
gravity zero)? ``a_rov`` holds ``-f_L`` ≈ ``-g_L``: an attitude error ``δθ`` of the linearisation
point would enter at first order, ``g δθ`` (0.05° is 8.6 mm/s², the size of the UAV accelerometer's
bias), and the factor would lose the accelerometer's tilt information. In ``n_gravity`` the
rover's term is a known acceleration in L: exact in ``R_LB``; its linearisation errors are
second order:

- gyro: ``(R̂_BL - R_BL) w`` ≈ ``|δθ| |w|``: 1e-3 rad (0.06°) x 0.6 rad/s = 6e-4 rad/s, below the
  UAV gyro's bias sigma, slowly varying (the gyro-bias state takes most of it);
- acceleration: ``alpha x δp + w x (w x δp) + 2 w x δv``: 1 mm and 10 mm/s off at 0.6 rad/s give
  ~1.2e-2 m/s² at most; the fixed-lag form linearises at the newest estimate (mm, mm/s off), the
  batch form relinearises at its own solution (:data:`BATCH_RELINEARISE` passes);
- the variation ``a_rov - ā`` rotated by ``R̂_BL``: ``δθ`` times it (``ȧ Δt / 2``, mm/s² at 10 ms
  keyframes): negligible.

On noise-free samples of the simulator's rover-drive the preintegration predicts the true relative
state to 1 um over 10 ms and 0.1 mm over 100 ms (``tests/backend/test_smoother_rover.py``; the
rest is the Savitzky-Golay derivative ``alpha``).

Noise: the pseudo gyro adds the rover gyro's white noise (``R_BL`` rotates an isotropic density
into itself) and ``n_gravity`` the rover accelerometer's: both densities are added to the
preintegration's (unscaled: ``imu_noise_scale`` is the UAV's vibration, the rover's IMU has none).

Biases: the rover IMU's are absorbed, not estimated. Its gyro bias ``b_gR`` enters the pseudo
gyro as ``-R_BL R_LR b_gR`` (and the centripetal and Coriolis terms through ``w``), its
accelerometer bias as ``-R_LR b_aR`` in ``n_gravity``: both constant in L, so the UAV's bias
states (in B) take them while ``R_LB`` holds; as the UAV turns relative to L (the rover weaves
under a UAV heading at it) the absorbed part turns in B at ``|b| |w_LB|``, which the bias states
follow only with a faster random walk: :data:`ROVER_ACCEL_BIAS_WALK` and
:data:`ROVER_GYRO_BIAS_WALK` are added to their densities (the combined factor's; the
``imu+between`` form keeps the rig's). What absorbing costs is measured by ``bench/rover.py
--true-rover-bias`` (the recording's rover IMU with its true initial biases removed). A second
bias variable (in R or L) would estimate them instead; GTSAM's IMU factors take neither a
time-varying nor a variable ``n_gravity``, so it needs a custom factor (a Python ``CustomFactor``
is slow in the fixed-lag's update, ``fixed_lag.py``) -- not done here.

``--rover-model constant-velocity`` (no rover IMU): :class:`~nvbm.backend.rover.ConstantRateRover`
gives ``w`` (held, from the PnP attitudes and the UAV gyro), ``alpha = 0`` and ``f_L = -g_L``
(gravity in L turned by ``-w``); the rover's linear acceleration is unmodelled and left to the
accelerometer-bias state, whose random walk is then the TDKF's constant-velocity one
(``CV_ACCEL_BIAS_RANDOM_WALK``). Only the fixed-lag form uses it, and only beside the TDKF (the
model is the filter's, driven by it as it runs: the smoother reads its rate at each keyframe); the
batch form would need the rover's rate over the whole recording, which that model does not keep,
and keeps the static model.
"""

from __future__ import annotations

import math
from typing import Sequence

import gtsam
import numpy as np

from .factors import imu_segments

__all__ = ["BATCH_RELINEARISE", "RelativeImu", "relative_imu", "rover_accel_L", "pseudo_gyro"]

#: Random-walk densities added to the UAV's bias states on a moving rover (accelerometer m/s³/√Hz,
#: gyro rad/s²/√Hz; the combined IMU factor's): the rover IMU's biases they absorb turn in B as the
#: UAV turns relative to L (module docstring), at ``|b| |w_LB|``.
ROVER_ACCEL_BIAS_WALK = 0.03
ROVER_GYRO_BIAS_WALK = 2e-3

#: Extra batch solves with the rover terms relinearised at the previous solution (the first
#: linearises at the initial trajectory: the TDKF's, or PnP).
BATCH_RELINEARISE = 1


def rover_accel_L(w_L, alpha_L, f_L, p_L, v_L, t_LR) -> np.ndarray:
    """``a_rov = -f_L - alpha x r - w x (w x r) - 2 w x v`` with ``r = p - t_LR`` (module docstring):
    ``p'' - R_LB f_B``, the rover's part of B's acceleration in L."""
    w = np.asarray(w_L, dtype=np.float64)
    r = np.asarray(p_L, dtype=np.float64) - np.asarray(t_LR, dtype=np.float64)
    return (-np.asarray(f_L, dtype=np.float64) - np.cross(alpha_L, r) - np.cross(w, np.cross(w, r))
            - 2.0 * np.cross(w, v_L))


def pseudo_gyro(gyro_B, R_LB, w_L) -> np.ndarray:
    """B's rate relative to L, in B: ``w_B - R_BL w_L``."""
    return np.asarray(gyro_B, dtype=np.float64) - np.asarray(R_LB).T @ np.asarray(w_L, dtype=np.float64)


def relative_imu(factors, rover) -> "RelativeImu | None":
    """The smoother's relative preintegration for ``rover`` (a :class:`~nvbm.backend.rover.RoverMotion`
    or :class:`~nvbm.backend.rover.ConstantRateRover`), or ``None`` for a static rover (``rover``
    ``None``: the factors as they are, bit for bit). On a moving rover gravity cancels: the
    gravity-direction variable of the self-calibration is switched off in ``factors``."""
    if rover is None:
        return None
    factors.estimate_gravity = False
    cfg = getattr(rover, "cfg", None)
    if cfg is not None:  # the rover's IMU (RoverMotion)
        return RelativeImu(factors, rover, t_LR=cfg.t_LR, gyro_noise_density=cfg.gyro_noise_density,
                           accel_noise_density=cfg.accel_noise_density)
    from nvbm.backend.rover import CV_ACCEL_BIAS_RANDOM_WALK

    # the constant-rate model: the rover's linear acceleration is the accelerometer bias's to follow
    return RelativeImu(factors, rover, t_LR=getattr(rover, "t_LR", np.zeros(3)),
                       accel_bias_walk=CV_ACCEL_BIAS_RANDOM_WALK)


def _exp(phi: np.ndarray) -> np.ndarray:
    """SO(3) exponential (Rodrigues)."""
    th2 = float(phi @ phi)
    K = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if th2 < 1e-12:
        return np.eye(3) + K + 0.5 * K @ K
    th = math.sqrt(th2)
    return np.eye(3) + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / th2) * K @ K


class RelativeImu:
    """Preintegrations on a moving rover (module docstring), for both smoother forms.

    Args:
        factors: the smoother's :class:`~nvbm.backend.smoother.factors.Factors` (its params are
            the template: noise densities, bias random walks, integration noise).
        rover: anything with ``at(t) -> (w_L, alpha_L, f_L, g_L)`` on the camera clock
            (:class:`~nvbm.backend.rover.RoverMotion`, :class:`~nvbm.backend.rover.ConstantRateRover`).
        t_LR: the rover IMU's position in L (the rig's ``[rover_imu] t_LR``; zeros for the
            constant-rate model).
        gyro_noise_density, accel_noise_density: the rover IMU's (added to the preintegration's).
        accel_bias_walk, gyro_bias_walk: added to the UAV bias states' random walks (the combined
            factor's; default :data:`ROVER_ACCEL_BIAS_WALK`, :data:`ROVER_GYRO_BIAS_WALK`).
    """

    def __init__(self, factors, rover, *, t_LR=(0.0, 0.0, 0.0), gyro_noise_density: float = 0.0,
                 accel_noise_density: float = 0.0, accel_bias_walk: float | None = None,
                 gyro_bias_walk: float | None = None):
        self.f = factors
        self.rover = rover
        self.t_LR = np.asarray(t_LR, dtype=np.float64).reshape(3)
        base = factors.imu_params
        self._acc_cov = np.asarray(base.getAccelerometerCovariance()) + np.eye(3) * accel_noise_density**2
        self._gyro_cov = np.asarray(base.getGyroscopeCovariance()) + np.eye(3) * gyro_noise_density**2
        self._int_cov = np.asarray(base.getIntegrationCovariance())
        self._combined = factors.combined
        if self._combined:
            qa = ROVER_ACCEL_BIAS_WALK if accel_bias_walk is None else accel_bias_walk
            qg = ROVER_GYRO_BIAS_WALK if gyro_bias_walk is None else gyro_bias_walk
            self._bias_acc_cov = np.asarray(base.getBiasAccCovariance()) + np.eye(3) * qa**2
            self._bias_gyro_cov = np.asarray(base.getBiasOmegaCovariance()) + np.eye(3) * qg**2

    def params(self, n_gravity: np.ndarray):
        """Preintegration params with ``n_gravity`` (the interval's rover acceleration) and the noise."""
        g = np.asarray(n_gravity, dtype=np.float64)
        p = gtsam.PreintegrationCombinedParams(g) if self._combined else gtsam.PreintegrationParams(g)
        # a rover whose motion is not measured now (the live smoother's fallback, rover_node.py) says how
        # much its model leaves out: (accelerometer, gyro noise density, accelerometer-bias walk) added
        qa, qg, qb = getattr(self.rover, "unmodelled", None) or (0.0, 0.0, 0.0)
        p.setAccelerometerCovariance(self._acc_cov + np.eye(3) * qa**2)
        p.setGyroscopeCovariance(self._gyro_cov + np.eye(3) * qg**2)
        p.setIntegrationCovariance(self._int_cov)
        if self._combined:
            p.setBiasAccCovariance(self._bias_acc_cov + np.eye(3) * qb**2)
            p.setBiasOmegaCovariance(self._bias_gyro_cov)
        return p

    def segments(self, bias: gtsam.imuBias.ConstantBias, ts: Sequence[float], acc, gyro, t0: float, t1: float,
                 R_i: np.ndarray, p_i: np.ndarray, v_i: np.ndarray):
        """``[(dt, f_B, pseudo gyro), ...]`` over ``[t0, t1]`` and the mean ``a_rov`` over it, at the
        linearisation point ``R_i, p_i, v_i`` (B's attitude, position, velocity in L at ``t0``)."""
        b_g = np.asarray(bias.gyroscope(), dtype=np.float64)
        b_a = np.asarray(bias.accelerometer(), dtype=np.float64)
        R = np.array(R_i, dtype=np.float64)
        p = np.array(p_i, dtype=np.float64)
        v = np.array(v_i, dtype=np.float64)
        at = self.rover.at
        out = []
        a_sum = np.zeros(3)
        t = t0
        T = 0.0
        for dt, a, w in imu_segments(ts, acc, gyro, t0, t1):
            if dt <= 0.0:
                continue
            w_L, alpha_L, f_L, _ = at(t + 0.5 * dt)
            # the linearisation point at mid-segment: one fixed-point pass of the relative rate
            w_rel = w - R.T @ w_L
            Rm = R @ _exp((w_rel - b_g) * (0.5 * dt))
            w_rel = w - Rm.T @ w_L
            a_rov = rover_accel_L(w_L, alpha_L, f_L, p + (0.5 * dt) * v, v, self.t_LR)
            out.append((dt, a, w_rel, Rm, a_rov))
            a_sum += dt * a_rov
            acc_L = Rm @ (a - b_a) + a_rov
            p = p + dt * v + (0.5 * dt * dt) * acc_L
            v = v + dt * acc_L
            R = R @ _exp((w_rel - b_g) * dt)
            t += dt
            T += dt
        a_mean = a_sum / T if T > 0 else np.zeros(3)
        # the rover term's variation about its mean goes into the accelerometer, rotated by the
        # linearisation point (an attitude error times the variation only: second order)
        return [(dt, a + Rm.T @ (a_rov - a_mean), w_rel) for dt, a, w_rel, Rm, a_rov in out], a_mean

    def pim(self, bias: gtsam.imuBias.ConstantBias, ts: Sequence[float], acc, gyro, t0: float, t1: float,
            R_i: np.ndarray, p_i: np.ndarray, v_i: np.ndarray):
        """The preintegration of ``[t0, t1]`` (samples as for :func:`~.factors.imu_segments`) on the
        moving rover, linearised at ``R_i, p_i, v_i``: its params' ``n_gravity`` is the interval's
        mean rover acceleration, so ``pim.predict`` and the IMU factors use it as they are."""
        segs, a_mean = self.segments(bias, ts, acc, gyro, t0, t1, R_i, p_i, v_i)
        params = self.params(a_mean)
        pim = (gtsam.PreintegratedCombinedMeasurements(params, bias) if self._combined
               else gtsam.PreintegratedImuMeasurements(params, bias))
        for dt, a, w in segs:
            pim.integrateMeasurement(a, w, dt)
        return pim

    def pim_at(self, bias, ts, acc, gyro, t0: float, t1: float, nav: gtsam.NavState):
        """:meth:`pim` linearised at a ``NavState``."""
        return self.pim(bias, ts, acc, gyro, t0, t1, nav.attitude().matrix(), np.asarray(nav.position()),
                        np.asarray(nav.velocity()))


def smoother_rovers(rover, with_tdkf: bool):
    """``((fixed-lag model, batch model), (fixed-lag rover, batch rover))`` for the runner's
    ``rover`` (``None``: static): the rover IMU's :class:`~nvbm.backend.rover.RoverMotion` serves
    both forms; the constant-rate model (driven by the TDKF as it runs) the fixed-lag form only,
    beside a TDKF (module docstring); otherwise the static model."""
    if rover is None:
        return ("static", "static"), (None, None)
    if getattr(rover, "cfg", None) is not None:
        return ("imu", "imu"), (rover, rover)
    if with_tdkf:
        return ("constant-velocity", "static"), (rover, None)
    return ("static", "static"), (None, None)
