"""The back end (rover side, paper §IV-B): NVBMs, tracks and IMU in, pose estimates out.

Modules: ``pnp`` (PnP with propagated covariance), ``madgwick`` (orientation, PnP yaw),
``tdkf`` (the translation decoupled Kalman filter), ``pipeline`` (``BackEnd``: PnP -> Madgwick ->
TDKF), ``smoother`` (the GTSAM fixed-lag and batch smoothers), ``geometry`` (rotation helpers),
``node`` (the Zenoh node). The public names load lazily, so that importing the filter does not
load GTSAM.
"""

if __name__ != "nvbm.backend":  # a bare `import backend` from a checkout would cache numba kernels under that name
    raise ImportError("import nvbm.backend, not backend: the project's folders install as the nvbm package")

_PUBLIC = {
    "BackEnd": "pipeline", "BackEndConfig": "pipeline", "Tdkf": "tdkf", "Madgwick": "madgwick",
    "PnpSolver": "pnp", "FixedLagSmoother": "smoother", "BatchSmoother": "smoother", "SmootherConfig": "smoother",
}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name in _PUBLIC:
        import importlib

        return getattr(importlib.import_module(f".{_PUBLIC[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
