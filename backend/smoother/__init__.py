"""GTSAM factor-graph smoother: the alternative to the paper's TDKF (DESIGN.md block 8).

States per keyframe ``k`` (one keyframe per NVBM window by default, 100 Hz):
``X(k)`` = ``T_LB`` (Pose3), ``V(k)`` = velocity of B in L (m/s), ``B(k)`` = IMU bias
(accelerometer m/s², gyro rad/s). Landmark variables ``L(id)`` (Point3, metres in L) are held by
priors from the rig's survey; each ``landmark_memory_s`` segment of time has its own (see
:class:`SmootherConfig`: what the projections teach them is bounded in time). The factors
(preintegrated IMU, robust projections, landmark priors) are built in ``factors.py``. With
``SmootherConfig.calibration`` online (default when the rig declares ``[uncertainty]``) the
declared calibration parameters and a persistent landmark map are variables too
(``calibration.py``).

Two forms:

* :class:`FixedLagSmoother` (``fixed_lag.py``) -- real time: iSAM2 over ``lag_s``, a keyframe per
  NVBM window, an IMU-rate prediction per IMU sample; the Bayes tree kept in time order
  (``ordering.py``) so that old keyframes leave the window cheaply; a Levenberg-Marquardt warm-up
  (``warmup.py``).
* :class:`BatchSmoother` (``batch.py``) -- offline: the same factors over the whole recording,
  Levenberg-Marquardt initialised from PnP per keyframe or from a caller's trajectory.

Times are the camera clock (the caller adds ``rig.camera_imu.time_offset_s`` to IMU times).
``SmootherEstimate.update_ms`` is the wall time of the call that produced the estimate
(``timing.py``), reported for the benchmark (``bench/smoother.py``) and the live comparison; it
never changes the estimate.
"""

from .batch import BatchSmoother
from .config import IMU_FACTORS, ROBUST_KERNELS, SmootherConfig, SmootherError, SmootherEstimate
from .fixed_lag import FixedLagSmoother

__all__ = [
    "SmootherConfig", "SmootherEstimate", "FixedLagSmoother", "BatchSmoother", "SmootherError",
    "ROBUST_KERNELS", "IMU_FACTORS",
]
