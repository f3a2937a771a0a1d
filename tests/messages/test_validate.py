"""Whole-recording checks before a run (#14 items 5-7): no IMU, too few landmarks, too short, too
long, gaps. Each case was a silent empty result with exit 0 (or a memory error) before."""

from __future__ import annotations

import logging
import re
from dataclasses import replace

import numpy as np
import pytest

from nvbm.cli import main
from nvbm.messages.errors import RecordingError, RigError
from nvbm.messages.events import make_events, make_imu, make_poses
from nvbm.messages.formats.ecd import IMU_TXT
from nvbm.messages.recording import open_recording, write_recording
from nvbm.messages.validate import MAX_GAP_S, check_for_run

ALL = ("tdkf", "smoother", "batch")


def _events(t_end: float, n: int = 400, seed: int = 0, *, tail: list[float] = ()) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.sort(np.concatenate([rng.uniform(0.0, t_end, n), tail]))
    return make_events(t, rng.integers(0, 640, t.size), rng.integers(0, 480, t.size), rng.integers(0, 2, t.size))


def _imu(t0: float, t1: float, rate_hz: float = 200.0) -> np.ndarray:
    t = t0 + np.arange(round((t1 - t0) * rate_hz)) / rate_hz
    return make_imu(t, np.tile([0.0, 0.0, 9.81], (t.size, 1)), np.zeros((t.size, 3)))


def _gt(t0: float, t1: float) -> np.ndarray:
    t = np.linspace(t0, t1, 5)
    return make_poses(t, np.tile([0.0, 0.0, 3.0], (t.size, 1)), np.tile([0.0, 0.0, 0.0, 1.0], (t.size, 1)))


@pytest.fixture
def write(tmp_path, paper_rig):
    """Write a recording folder (events.txt) and open it; ``imu=None`` writes no imu.txt."""

    def _write(name="rec", *, events=None, imu="default", gt=None, rig=paper_rig):
        ev = _events(0.2) if events is None else events
        im = _imu(0.0, 0.2) if isinstance(imu, str) else imu
        folder = write_recording(tmp_path / name, rig, ev, im, gt)
        return open_recording(folder)

    return _write


# --- item 5: the IMU


def test_no_imu_txt_is_an_error_when_estimators_run(write):
    rec = write(imu=None)
    with pytest.raises(RecordingError, match=r"rec: no imu\.txt; the estimators need the IMU .*--estimators none"):
        check_for_run(rec, ALL)


def test_empty_imu_txt_is_an_error_when_estimators_run(write):
    rec = write()
    rec.imu_path.write_text("# t ax ay az gx gy gz\n")  # comments only: no sample
    with pytest.raises(RecordingError, match=rf"{IMU_TXT}: no IMU samples in the file; the estimators need the IMU"):
        check_for_run(rec, ("tdkf",))


def test_no_imu_with_the_front_end_alone_is_a_warning(write, caplog):
    rec = write(imu=None)
    with caplog.at_level(logging.WARNING, logger="nvbm.messages.validate"):
        checked = check_for_run(rec, ())
    assert checked.imu().shape[0] == 0
    (record,) = caplog.records
    assert "no imu.txt" in record.getMessage() and "NVBMs (nvbm.csv)" in record.getMessage()


def test_imu_on_another_clock_is_an_error(write):
    rec = write(imu=_imu(1000.0, 1000.2))
    with pytest.raises(RecordingError, match=r"the IMU samples .* and the events .* do not overlap"):
        check_for_run(rec, ALL)


# --- item 6: the landmarks


def test_three_landmarks_is_a_rig_error_when_estimators_run(tmp_path, write, paper_rig):
    rig3 = replace(paper_rig, landmarks=paper_rig.landmarks[:3])
    rig_file = tmp_path / "rig3.toml"
    rig3.save(rig_file)
    rec = open_recording(write(rig=rig3).path, rig_file)
    line = rig_file.read_text().split("\n").index("[[landmark]]") + 1
    with pytest.raises(RigError, match=rf"rig3\.toml:{line} \[landmark\]: 3 landmarks; a pose needs at least 4 \(PnP\)"):
        check_for_run(rec, ("smoother",))


def test_three_landmarks_with_the_front_end_alone_is_a_warning(write, paper_rig, caplog):
    rec = write(rig=replace(paper_rig, landmarks=paper_rig.landmarks[:3]))
    with caplog.at_level(logging.WARNING, logger="nvbm.messages.validate"):
        check_for_run(rec, ())
    assert any("3 landmarks" in r.getMessage() for r in caplog.records)


# --- item 7: span and gaps


def test_one_event_is_too_short(write):
    rec = write(events=_events(0.0, n=1))
    with pytest.raises(RecordingError, match=r"events\.txt: the events span 0 s .*expected at least one front-end window"):
        check_for_run(rec, ())


def test_a_last_event_at_1e10_s_is_an_error(write):
    rec = write(events=_events(0.2, tail=[1e10]))
    with pytest.raises(RecordingError, match=r"events\.txt: the events span 1e\+10 s .*expected at most a day"):
        check_for_run(rec, (), allow_gaps=True)  # a day is the limit even with gaps allowed


def test_ground_truth_over_a_day_is_an_error(write):
    rec = write(gt=_gt(0.0, 2 * 86_400.0))
    with pytest.raises(RecordingError, match=r"groundtruth\.txt: the ground-truth poses span 172800 s"):
        check_for_run(rec, ())


def test_an_event_gap_names_the_line_after_it(write):
    ev = _events(0.2, tail=[0.2 + MAX_GAP_S + 5.0, 0.2 + MAX_GAP_S + 5.1])
    rec = write(events=ev, imu=_imu(0.0, 70.0))
    # the header line count of events.txt is 0: event k is line k + 1
    k = int(np.argmax(np.diff(ev["t"]) > MAX_GAP_S)) + 1
    checked = check_for_run(rec, ())
    with pytest.raises(RecordingError, match=rf"events\.txt:{k + 1}: no event for 6[0-9.]+ s .*--allow-gaps"):
        for _ in checked.events(batch_events=50):
            pass
    # allowed: every event streams
    assert sum(b.shape[0] for b in check_for_run(rec, (), allow_gaps=True).events(batch_events=50)) == ev.shape[0]


def test_an_imu_gap_names_its_line(write):
    imu = np.concatenate([_imu(0.0, 0.1), _imu(100.0, 100.2)])
    rec = write(imu=imu, events=_events(100.2))
    with pytest.raises(RecordingError, match=r"imu\.txt:21: no IMU sample for 99\.9[0-9]* s .*--allow-gaps"):
        check_for_run(rec, ())
    assert check_for_run(rec, (), allow_gaps=True).imu().shape[0] == imu.shape[0]


def test_checked_recording_reads_like_the_source(write):
    rec = write(gt=_gt(0.0, 0.2))
    checked = check_for_run(rec, ALL)
    assert checked.path == rec.path and checked.rig is rec.rig and checked.events_path == rec.events_path
    assert checked.duration_s() == rec.duration_s()
    np.testing.assert_array_equal(checked.imu(), rec.imu())
    np.testing.assert_array_equal(checked.groundtruth(), rec.groundtruth())
    np.testing.assert_array_equal(np.concatenate(list(checked.events(100))), np.concatenate(list(rec.events(100))))


# --- through the CLI: one line, exit 2; or a warning line and the NVBMs


@pytest.mark.parametrize(
    "case, message",
    [
        ("no_imu", r"rec: no imu\.txt; the estimators need the IMU"),
        ("three_landmarks", r"rig\.toml:\d+ \[landmark\]: 3 landmarks"),
        ("one_event", r"the events span 0 s"),
        ("late_event", r"the events span 1e\+10 s"),
        ("imu_gap", r"imu\.txt:21: no IMU sample for 99\.9"),
    ],
)
def test_cli_run_refuses_with_one_line(tmp_path, write, paper_rig, capsys, case, message):
    kw = {
        "no_imu": dict(imu=None),
        "three_landmarks": dict(rig=replace(paper_rig, landmarks=paper_rig.landmarks[:3])),
        "one_event": dict(events=_events(0.0, n=1)),
        "late_event": dict(events=_events(0.2, tail=[1e10])),
        "imu_gap": dict(imu=np.concatenate([_imu(0.0, 0.1), _imu(100.0, 100.2)]), events=_events(100.2)),
    }[case]
    rec = write(**kw)
    code = main(["-q", "run", str(rec.path), "--out", str(tmp_path / "out"), "--no-plots"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("nvbm: error: "), err
    assert re.search(message, err[0]), err[0]


def test_cli_allow_gaps_and_front_end_alone_without_imu(tmp_path, write, capsys, caplog):
    rec = write(imu=None, events=_events(0.2, tail=[100.0]))
    assert main(["-q", "run", str(rec.path), "--out", str(tmp_path / "out"), "--no-plots", "--estimators", "none"]) == 2
    assert "no event for 99.8" in capsys.readouterr().err
    out2 = tmp_path / "out2"
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        code = main(["-q", "run", str(rec.path), "--out", str(out2), "--no-plots", "--estimators", "none",
                     "--allow-gaps"])
    assert code == 0 and "Traceback" not in capsys.readouterr().err
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "no imu.txt: the front end alone writes the NVBMs (nvbm.csv)" in warnings[0]
    assert (out2 / "nvbm.csv").is_file() and not (out2 / "tdkf.tum").exists()
