"""nvbm.runner / nvbm.run_files: computing a run apart from writing it changes no output.

``run_offline`` streams the front end's outputs into the folder as they come; ``compute_run``
alone keeps them in memory and ``write_run`` writes the folder afterwards. Both must give the same
files, byte for byte, and the same report apart from wall-clock figures.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from nvbm.messages.events import NVBM_DTYPE, TRACK_DTYPE
from nvbm.messages.outputs import json_default
from nvbm.messages.recording import open_recording
from nvbm.run_files import MemorySink, RunFiles, write_run
from nvbm.runner import OfflineRun, RunError, compute_run, run_offline
from nvbm.sim.generate import run_sim

WALL_CLOCK = {"wall_s", "realtime_factor", "events_per_s", "timing_ms"}


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    """1.5 s of paper-square (with ground truth and pixel truth)."""
    return run_sim("paper-square", tmp_path_factory.mktemp("runner") / "rec", seed=1, duration_s=1.5, fmt="npz",
                   progress=False)


def without_wall_clock(report: dict) -> dict:
    out = {k: v for k, v in report.items() if k not in WALL_CLOCK}
    for k, v in out.items():  # the estimators' own stats hold timings too (update_ms_max, ...)
        if isinstance(v, dict):
            out[k] = {kk: vv for kk, vv in v.items() if "_ms" not in str(kk)}
    return out


def test_computed_in_memory_then_written_equals_the_streamed_run(rec, tmp_path):
    streamed = run_offline(open_recording(rec), tmp_path / "streamed", estimators=("tdkf", "smoother"))
    run = compute_run(open_recording(rec), estimators=("tdkf", "smoother"))
    assert isinstance(run, OfflineRun) and isinstance(run.sink, MemorySink)
    assert not any(tmp_path.glob("*.csv"))  # computing wrote nothing
    nv, tk = run.frontend_outputs()
    assert nv.dtype == NVBM_DTYPE and tk.dtype == TRACK_DTYPE
    assert (nv.shape[0], tk.shape[0]) == (run.n_nvbm, run.n_track_rows) == (streamed.n_nvbm, streamed.n_track_rows)
    assert run.n_nvbm > 0 and set(run.estimates) == {"tdkf", "smoother"}
    (tmp_path / "memory").mkdir()
    files = write_run(run, tmp_path / "memory")
    assert list(files) == list(streamed.files)  # the same names, in the order `nvbm run` lists them
    for name in ("nvbm", "tracks", "mcap", "tdkf", "smoother"):
        assert files[name].read_bytes() == streamed.files[name].read_bytes(), name
    a = without_wall_clock(json.loads(streamed.files["report"].read_text()))
    b = without_wall_clock(json.loads(files["report"].read_text()))
    assert b == without_wall_clock(json.loads(json.dumps(run.report, default=json_default)))  # what it computed
    # the front end is scored on the rows as the CSV files hold them when streamed (1 us, 1e-4 px),
    # on the unrounded rows in memory: the same figures to that precision
    fa, fb = a.pop("frontend_metrics"), b.pop("frontend_metrics")
    assert a == b
    assert fa.keys() == fb.keys() and fa["wrong_identifications"] == fb["wrong_identifications"] == 0
    for k in ("centroid_error_mean_px", "track_error_mean_px", "identification_rate", "freq_error_max_hz"):
        assert fb[k] == pytest.approx(fa[k], abs=1e-4), k


def test_a_streamed_run_is_written_where_it_streamed(rec, tmp_path):
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    with RunFiles(tmp_path / "a") as sink:
        run = compute_run(open_recording(rec), sink=sink)  # the front end alone
        assert run.estimates == {} and "frontend_metrics" in run.report
        with pytest.raises(ValueError, match="streamed into"):
            write_run(run, tmp_path / "b")
        files = write_run(run, tmp_path / "a", plots=True)
    assert {"nvbm", "tracks", "mcap", "report", "report_md", "plot_ltkf"} <= set(files)
    nv, tk = run.frontend_outputs()  # read back from the files
    assert nv.shape[0] == run.n_nvbm > 0 and np.isnan(tk["var_px2"]).all()
    assert not any(tmp_path.joinpath("b").iterdir())


def test_unknown_estimator_is_refused_before_any_work(rec):
    with pytest.raises(RunError, match="unknown estimator 'ekf'"):
        compute_run(open_recording(rec), estimators=("tdkf", "ekf"))
