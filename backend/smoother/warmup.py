"""The fixed-lag smoother's first keyframes, solved by Levenberg-Marquardt before iSAM2 takes over.

Why: at the first keyframes the velocity is known only through its loose prior while a 10 ms IMU
factor constrains the states tightly: iSAM2's Cholesky declares that system indeterminant (with an
initial velocity sigma above ~0.2 m/s). LM's damping solves it; after ``warmup_keyframes`` the
projections have fixed the velocity and the graph is handed to iSAM2 whole, so no information is
lost.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from .config import SmootherEstimate
from .factors import GTSAM_ERRORS, finite, insert_state, to_estimate

#: Largest warm-up (variables) whose pose covariance falls back to a dense inverse: numpy's
#: threaded BLAS on a bigger matrix is slow on a loaded machine.
_DENSE_COVARIANCE_MAX_DIM = 200


class Warmup:
    """The warm-up graph, its values at the last LM solution and every key's time stamp."""

    def __init__(self):
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.stamps: dict[int, float] = {}
        self.t0 = math.nan
        self.params = gtsam.LevenbergMarquardtParams()
        self.params.setMaxIterations(20)
        self.params.setRelativeErrorTol(1e-7)
        self.params.setAbsoluteErrorTol(0.0)

    def add_state(self, k: int, t: float, pose, v, bias) -> None:
        if not self.stamps:
            self.t0 = t
        insert_state(self.values, k, pose, np.asarray(v, dtype=np.float64), bias)
        for key in (X(k), V(k), B(k)):
            self.stamps[key] = t

    def solve(self, k: int, t: float, covariance: bool) -> SmootherEstimate:
        self.values = gtsam.LevenbergMarquardtOptimizer(self.graph, self.values, self.params).optimize()
        pose, v, bias = self.values.atPose3(X(k)), self.values.atVector(V(k)), self.values.atConstantBias(B(k))
        if not finite(pose.matrix(), v, bias.vector()):
            raise RuntimeError("warm-up estimate is not finite")
        cov = None
        if covariance:
            try:
                cov = gtsam.Marginals(self.graph, self.values).marginalCovariance(X(k))
            except GTSAM_ERRORS:
                # GTSAM's Cholesky fails on the first, ill-conditioned keyframes: dense inverse of
                # the then small information matrix, X(k) ordered first.
                if self.values.dim() > _DENSE_COVARIANCE_MAX_DIM:
                    return to_estimate(t, pose, v, bias, None, 0.0, True)
                keys = [X(k)] + [key for key in self.values.keys() if key != X(k)]
                H, _ = self.graph.linearize(self.values).hessian(gtsam.Ordering(keys))
                try:
                    cov = np.linalg.solve(H, np.eye(H.shape[0])[:, :6])[:6]
                except np.linalg.LinAlgError:
                    cov = None
            if cov is not None and not (
                np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(0.5 * (cov + cov.T)) > 0)
            ):
                cov = None
        return to_estimate(t, pose, v, bias, cov, 0.0, True)
