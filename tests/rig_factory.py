"""A paper-like test rig, importable by name from any test (``from rig_factory import make_rig``):
several test folders have their own ``conftest``, so ``from conftest import ...`` finds whichever
was imported first."""

from __future__ import annotations

import numpy as np

from nvbm.messages.rig import Camera, CameraImu, ImuNoise, Landmark, Rig

PAPER_FREQS = (200.0, 250.0, 300.0, 350.0, 400.0, 500.0, 600.0)


def make_rig(
    freqs=PAPER_FREQS,
    *,
    positions=None,
    width=640,
    height=480,
    f_px=772.5,
    distortion=(0.0, 0.0, 0.0, 0.0, 0.0),
    t_CB=(0.0, 0.0, 0.0),
    time_offset_s=0.0032,
    gravity=9.81,
) -> Rig:
    """A paper-like rig: landmarks ~1 m apart on a 3x3x3 m rover, not coplanar."""
    if positions is None:
        base = np.array(
            [[0.0, 0.0, 0.5], [0.0, 1.0, 1.0], [1.0, -1.0, 1.5], [-1.0, 0.5, 2.0],
             [0.5, 1.2, 2.5], [-0.8, -1.2, 0.8], [1.2, 0.3, 2.2]]
        )
        positions = base[: len(freqs)]
    lms = tuple(
        Landmark(i + 1, float(f), np.asarray(p, dtype=float)) for i, (f, p) in enumerate(zip(freqs, positions))
    )
    R_CB = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    return Rig(
        camera=Camera(width, height, f_px, f_px, width / 2, height / 2, tuple(distortion)),
        camera_imu=CameraImu(R_CB, np.asarray(t_CB, dtype=float), time_offset_s),
        imu=ImuNoise(200.0, 1.2e-4, 5.9e-4, 1.0e-5, 1.0e-4, gravity),
        landmarks=lms,
    )
