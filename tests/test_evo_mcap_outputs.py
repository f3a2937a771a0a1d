"""Result files open in the usual tools: evo's APE on the TDKF's TUM file against groundtruth.txt."""

from __future__ import annotations

import numpy as np
import pytest

evo_sync = pytest.importorskip("evo.core.sync")
from evo.core import metrics  # noqa: E402
from evo.tools import file_interface  # noqa: E402

from nvbm.messages.recording import open_recording  # noqa: E402
from nvbm.runner import run_offline  # noqa: E402
from nvbm.sim.generate import run_sim  # noqa: E402


def test_evo_ape_reads_tdkf_tum_against_groundtruth(tmp_path):
    folder = run_sim("tiny", tmp_path / "rec", seed=1, duration_s=2.0, progress=False)
    res = run_offline(open_recording(folder), tmp_path / "out", estimators=("tdkf",))
    traj_ref = file_interface.read_tum_trajectory_file(str(folder / "groundtruth.txt"))
    traj_est = file_interface.read_tum_trajectory_file(str(res.files["tdkf"]))
    assert traj_est.num_poses > 100
    traj_ref, traj_est = evo_sync.associate_trajectories(traj_ref, traj_est, max_diff=0.003)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))  # no alignment: both are T_LB in L
    rmse = ape.get_statistic(metrics.StatisticsType.rmse)
    # Must agree with the project's own metric on the same files (evo reads what we write).
    ours = float(np.linalg.norm(res.report["tdkf_metrics"]["position_rmse_m"]))
    assert rmse == pytest.approx(ours, rel=0.02), (rmse, ours)
    assert rmse < 0.5, rmse  # m (measured 0.11): the TDKF tracks the tiny flight; a garbled TUM file gives metres


def test_run_mcap_reads_back_with_the_mcap_reader(tmp_path):
    import json

    from mcap.reader import make_reader

    from nvbm.messages.events import ESTIMATE_DTYPE, NVBM_DTYPE, TRACK_DTYPE
    from nvbm.station.mcap_out import NVBM_TOPIC, TRACKS_TOPIC, RunMcapWriter

    rng = np.random.default_rng(0)
    nv = np.zeros(5, NVBM_DTYPE)
    nv["t"] = np.arange(5) * 0.01
    nv["landmark_id"] = [1, 2, 1, 2, 3]
    nv["u_px"] = rng.uniform(0, 320, 5)
    tr = np.zeros(3, TRACK_DTYPE)
    tr["t"] = [0.005, 0.010, 0.015]
    tr["v_px"] = rng.uniform(0, 240, 3)
    est = np.zeros(4, ESTIMATE_DTYPE)
    est["t"] = np.arange(4) * 0.005
    est["qw"] = 1.0
    est["px"] = rng.normal(size=4)
    est["status"] = 2
    with RunMcapWriter(tmp_path / "run.mcap") as w:
        w.write_rows(NVBM_TOPIC, nv)
        w.write_rows(TRACKS_TOPIC, tr)
        w.write_estimates("tdkf", est)
    with open(tmp_path / "run.mcap", "rb") as f:
        reader = make_reader(f)
        got: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            got.setdefault(channel.topic, []).append((schema.name, message.log_time, json.loads(message.data)))
    assert {t: len(v) for t, v in got.items()} == {"/nvbm": 5, "/tracks": 3, "/estimate/tdkf": 4, "/tdkf/pose": 4}
    assert [r["landmark_id"] for _, _, r in got["/nvbm"]] == [1, 2, 1, 2, 3]
    np.testing.assert_array_equal([r["u_px"] for _, _, r in got["/nvbm"]], nv["u_px"])
    assert got["/estimate/tdkf"][0][0] == "nvbm.EstimateRow"
    np.testing.assert_array_equal([r["px"] for _, _, r in got["/estimate/tdkf"]], est["px"])
    assert [lt for _, lt, _ in got["/tracks"]] == [5_000_000, 10_000_000, 15_000_000]
    assert got["/tdkf/pose"][1][2]["pose"]["position"]["x"] == pytest.approx(est["px"][1])
