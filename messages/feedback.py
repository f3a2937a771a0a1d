"""What the back end hands back to the front end's LTKF."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BackendFeedback:
    """The back end's latest estimate (camera clock ``t_s``).

    ``R_LB``/``p_LB``: pose of B in L; ``v_L``: velocity of B in L (m/s); ``gyro_bias_B``: optional
    gyro bias estimate (rad/s) that the LTKF subtracts from the gyro before its prediction.
    """

    t_s: float
    R_LB: np.ndarray
    p_LB: np.ndarray
    v_L: np.ndarray
    gyro_bias_B: np.ndarray | None = None
