"""What the back end hands back to the front end's LTKF, and the names of the rover IMU's states."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The rover IMU stream's states in the back end's heartbeat (``rover_imu.state`` is the index):
#: nothing heard yet, a sample within the staleness bound, nothing for longer than that.
ROVER_IMU_STATES = ("absent", "ok", "stale")
#: The rover model in use in the back end's heartbeat (``rover_model`` is the index).
ROVER_MODEL_CODES = ("static", "constant-velocity", "imu")


@dataclass(frozen=True)
class BackendFeedback:
    """The back end's latest estimate (camera clock ``t_s``).

    ``R_LB``/``p_LB``: pose of B in L; ``v_L``: velocity of B in L (m/s); ``gyro_bias_B``: optional
    gyro bias estimate (rad/s) that the LTKF subtracts from the gyro before its prediction;
    ``rover_w_L``: the rover's angular rate in L (rad/s; ``None``: a static rover), with which the
    front end turns the UAV gyro into B's rate relative to L (``w_B - R_LB^T w_L``, the offline
    runner's ``BackEnd.relative_gyro``): the landmarks move in C with the rover.
    """

    t_s: float
    R_LB: np.ndarray
    p_LB: np.ndarray
    v_L: np.ndarray
    gyro_bias_B: np.ndarray | None = None
    rover_w_L: np.ndarray | None = None
