"""evaluation.plots: which PNG plots are written from which inputs."""

from __future__ import annotations

import numpy as np

from nvbm.evaluation import make_plots
from nvbm.messages.events import ESTIMATE_DTYPE

ERROR_PLOTS = {"plot_position_error", "plot_orientation_error"}


def estimates_of(poses) -> np.ndarray:
    est = np.zeros(poses.shape[0], ESTIMATE_DTYPE)
    for k in poses.dtype.names:
        est[k] = poses[k]
    est["px"] += 0.002
    est["status"] = 2
    return est


def written(files: dict, tmp_path) -> set[str]:
    for name, path in files.items():
        assert path.parent == tmp_path and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    return set(files)


def test_every_plot_from_a_run_with_ground_truth(scene, tmp_path):
    rig, gt, nv, tk = scene
    hist = {"t_s": 0.5, "freqs_hz": list(np.repeat(rig.frequencies_hz, 20) + 0.5),
            "fit": {"means": list(rig.frequencies_hz), "stds": [1.0] * 7, "weights": [1 / 7] * 7}}
    files = make_plots(tmp_path, rig=rig, groundtruth=gt, report={"histogram_window": hist},
                       estimates={"tdkf": estimates_of(gt), "smoother": estimates_of(gt[::2])}, nvbms=nv, tracks=tk)
    assert written(files, tmp_path) == {"plot_trajectory", *ERROR_PLOTS, "plot_frequency_histogram", "plot_ltkf"}
    assert {p.name for p in tmp_path.iterdir()} == {p.name for p in files.values()}


def test_what_is_left_out_without_truth_estimates_or_outputs(scene, tmp_path):
    rig, gt, nv, tk = scene
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    files = make_plots(a, rig=rig, groundtruth=None, report={}, estimates={"tdkf": estimates_of(gt)}, nvbms=nv, tracks=tk)
    assert written(files, a) == {"plot_trajectory", "plot_ltkf"}  # no error plots without truth, no histogram
    files = make_plots(b, rig=rig, groundtruth=gt, report={}, estimates={"tdkf": estimates_of(gt)[:0]},
                       nvbms=nv[:0], tracks=tk)
    assert files == {} and not any(b.iterdir())  # no estimate, no NVBM: nothing to draw
