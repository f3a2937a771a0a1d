"""The front end (UAV side, paper §III, §IV-A): events and IMU in, NVBMs and LTKF tracks out.

Modules, in the order the data flows: ``transitions`` (polarity transitions and their
frequencies), ``clustering`` (the mixture fit over a window's frequencies), ``identify`` (landmarks
and their frequency tracks), ``centroids`` (a landmark's spot centre), ``gyro`` (the rotation from
the gyro rate), ``ltkf`` (landmark tracking Kalman filter), ``pipeline`` (:class:`FrontEnd`, which
chains them), ``node`` (the Zenoh node around it).
"""

if __name__ != "nvbm.frontend":  # a bare `import frontend` from a checkout would cache numba kernels under that name
    raise ImportError("import nvbm.frontend, not frontend: the project's folders install as the nvbm package")

from .centroids import blob_centroid, largest_blob
from .clustering import MIXTURE_FITS, GmmFit, fit_gmm_bic, fit_gmm_bic_sklearn
from .gyro import GyroIntegral
from .identify import Identification, LandmarkIdentifier
from .ltkf import Ltkf, LtkfConfig
from .pipeline import FrontEnd, FrontEndConfig, FrontEndOutput
from .transitions import TRANSITION_DTYPE, TransitionDetector

__all__ = [
    "FrontEnd",
    "FrontEndConfig",
    "FrontEndOutput",
    "TRANSITION_DTYPE",
    "TransitionDetector",
    "GmmFit",
    "MIXTURE_FITS",
    "fit_gmm_bic",
    "fit_gmm_bic_sklearn",
    "Identification",
    "LandmarkIdentifier",
    "blob_centroid",
    "largest_blob",
    "GyroIntegral",
    "Ltkf",
    "LtkfConfig",
]
