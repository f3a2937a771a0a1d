"""The contract shared by every nvbm process: dtypes, the rig, recording I/O, errors.

Imports neither zenoh nor gtsam at module level.
"""

if __name__ != "nvbm.messages":  # a bare `import messages` from a checkout would cache numba kernels under that name
    raise ImportError("import nvbm.messages, not messages: the project's folders install as the nvbm package")

from .errors import NvbmError, RecordingError, RigError
from .events import (
    EVENT_DTYPE,
    IMU_DTYPE,
    NVBM_DTYPE,
    POSE_DTYPE,
    ROVER_IMU_DTYPE,
    TRACK_DTYPE,
    make_events,
    make_imu,
    make_poses,
)
from .rig import Camera, CameraImu, ImuNoise, Landmark, Rig, RoverImu, load_calib_txt, load_rig

__all__ = [
    "NvbmError",
    "RecordingError",
    "RigError",
    "EVENT_DTYPE",
    "IMU_DTYPE",
    "POSE_DTYPE",
    "ROVER_IMU_DTYPE",
    "NVBM_DTYPE",
    "TRACK_DTYPE",
    "make_events",
    "make_imu",
    "make_poses",
    "Camera",
    "CameraImu",
    "ImuNoise",
    "Landmark",
    "Rig",
    "RoverImu",
    "load_calib_txt",
    "load_rig",
]
