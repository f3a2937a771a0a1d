"""Recording folder I/O: round trips, every malformed case with its line, the real ECD clip."""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from nvbm.messages.errors import RecordingError
from nvbm.messages.events import EVENT_DTYPE, IMU_DTYPE, POSE_DTYPE, make_events, make_imu, make_poses
from nvbm.messages.formats.common import RIG_TOML
from nvbm.messages.formats.ecd import (
    CALIB_TXT,
    EVENTS_TXT,
    GROUNDTRUTH_TXT,
    IMU_TXT,
    EventsTxtWriter,
    read_groundtruth,
    read_imu,
    write_events_txt,
    write_groundtruth_txt,
    write_imu_txt,
)
from nvbm.messages.formats.npz import EVENTS_NPZ, EventsNpzWriter, write_events_npz
from nvbm.messages.recording import Recording, open_recording, read_events, write_recording
from nvbm.messages.rig import load_calib_txt

# ../shared next to the repo (CI keeps it there too)
ECD = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ecd-shapes-rotation"

#: events.txt keeps t to 9 decimals: the read-back t is within half a nanosecond (plus rounding).
T_ATOL = 1e-9

RIG_WITHOUT_CAMERA = """\
[camera_imu]
R_CB = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
t_CB = [0.0, 0.0, 0.0]
time_offset_s = 0.0

[imu]
rate_hz = 200.0
gyro_noise_density = 1.2e-4
accel_noise_density = 5.9e-4
gyro_random_walk = 1.0e-5
accel_random_walk = 1.0e-4

[[landmark]]
id = 1
frequency_hz = 200.0
position = [0.0, 0.0, 0.5]
"""


def random_events(n: int, seed: int = 0, width: int = 240, height: int = 180) -> np.ndarray:
    """Time-ordered events with repeated timestamps (as real sensors give)."""
    rng = np.random.default_rng(seed)
    t = np.sort(43.0 + np.round(rng.random(n) * 0.5, 6))
    return make_events(t, rng.integers(0, width, n), rng.integers(0, height, n), rng.integers(0, 2, n))


def read_all(path, **kw) -> np.ndarray:
    batches = list(read_events(path, **kw))
    return np.concatenate(batches) if batches else np.empty(0, EVENT_DTYPE)


def assert_events_equal(a: np.ndarray, b: np.ndarray, t_atol: float = 0.0) -> None:
    assert a.dtype == EVENT_DTYPE and b.dtype == EVENT_DTYPE
    assert a.shape == b.shape
    np.testing.assert_allclose(a["t"], b["t"], rtol=0, atol=t_atol)
    for k in ("x", "y", "p"):
        np.testing.assert_array_equal(a[k], b[k])


def event_lines(n: int = 40, seed: int = 1) -> list[str]:
    ev = random_events(n, seed)
    return [f"{e['t']:.9f} {e['x']} {e['y']} {e['p']}" for e in ev]


def write_lines(path: Path, lines: list[str], *, final_newline: bool = True, eol: str = "\n") -> Path:
    path.write_bytes((eol.join(lines) + (eol if final_newline else "")).encode())
    return path


def random_imu(n: int = 50, seed: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_imu(10.0 + 0.005 * np.arange(n), rng.normal(0, 1, (n, 3)) + [0, 0, 9.81], rng.normal(0, 0.1, (n, 3)))


def random_poses(n: int = 30, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return make_poses(43.0 + 0.01 * np.arange(n), rng.normal(0, 2, (n, 3)), q)


# ---------------------------------------------------------------------------------------------
# Round trips


def test_events_txt_round_trip_and_format(tmp_path):
    ev = random_events(1000)
    write_events_txt(tmp_path / EVENTS_TXT, ev)
    first = (tmp_path / EVENTS_TXT).read_text().splitlines()[0]
    assert first == f"{ev['t'][0]:.9f} {ev['x'][0]} {ev['y'][0]} {ev['p'][0]}"
    assert_events_equal(read_all(tmp_path / EVENTS_TXT, width=240, height=180), ev, T_ATOL)


def test_events_npz_round_trip_readable_by_np_load(tmp_path):
    ev = random_events(1000)
    write_events_npz(tmp_path / EVENTS_NPZ, ev)
    with np.load(tmp_path / EVENTS_NPZ) as z:
        assert sorted(z.files) == ["p", "t", "x", "y"]
        for k in ("t", "x", "y", "p"):
            assert z[k].dtype == EVENT_DTYPE[k]
            np.testing.assert_array_equal(z[k], ev[k])
    assert_events_equal(read_all(tmp_path / EVENTS_NPZ, width=240, height=180), ev)


@pytest.mark.parametrize("name", [EVENTS_TXT, EVENTS_NPZ])
def test_batches_have_the_requested_size_and_concatenate_to_the_same(tmp_path, name):
    ev = random_events(101)
    (write_events_txt if name == EVENTS_TXT else write_events_npz)(tmp_path / name, ev)
    batches = list(read_events(tmp_path / name, batch_events=7))
    assert [b.shape[0] for b in batches] == [7] * 14 + [3]
    assert_events_equal(np.concatenate(batches), read_all(tmp_path / name))
    assert_events_equal(np.concatenate(batches), ev, T_ATOL)


@pytest.mark.parametrize("writer_cls,name", [(EventsTxtWriter, EVENTS_TXT), (EventsNpzWriter, EVENTS_NPZ)])
def test_streamed_writers_with_several_chunks(tmp_path, writer_cls, name):
    ev = random_events(500)
    cuts = [0, 3, 3, 120, 121, 499, 500]  # includes an empty chunk and a 1-event chunk
    with writer_cls(tmp_path / name) as w:
        for a, b in zip(cuts[:-1], cuts[1:]):
            w.write(ev[a:b])
    assert w.n_events == 500
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no temporary parts left
    assert_events_equal(read_all(tmp_path / name, batch_events=64), ev, T_ATOL)


def test_empty_events_round_trip(tmp_path):
    empty = np.empty(0, EVENT_DTYPE)
    write_events_txt(tmp_path / EVENTS_TXT, empty)
    write_events_npz(tmp_path / EVENTS_NPZ, empty)
    assert read_all(tmp_path / EVENTS_TXT).shape == (0,)
    assert read_all(tmp_path / EVENTS_NPZ).shape == (0,)


def test_npz_writer_finalises_on_exception(tmp_path):
    ev = random_events(20)
    with pytest.raises(RuntimeError):
        with EventsNpzWriter(tmp_path / EVENTS_NPZ) as w:
            w.write(ev[:10])
            raise RuntimeError("source died")
    assert_events_equal(read_all(tmp_path / EVENTS_NPZ), ev[:10])


def test_compressed_npz_reads_too(tmp_path):
    ev = random_events(300)
    np.savez_compressed(tmp_path / EVENTS_NPZ, t=ev["t"], x=ev["x"], y=ev["y"], p=ev["p"])
    assert_events_equal(read_all(tmp_path / EVENTS_NPZ, batch_events=50), ev)


def test_imu_round_trip(tmp_path):
    imu = random_imu()
    write_imu_txt(tmp_path / IMU_TXT, imu)
    back = read_imu(tmp_path / IMU_TXT)
    assert back.dtype == IMU_DTYPE and back.shape == imu.shape
    np.testing.assert_allclose(back["t"], imu["t"], rtol=0, atol=T_ATOL)
    for k in IMU_DTYPE.names[1:]:
        np.testing.assert_array_equal(back[k], imu[k])  # shortest repr: lossless


def test_groundtruth_round_trip(tmp_path):
    gt = random_poses()
    write_groundtruth_txt(tmp_path / GROUNDTRUTH_TXT, gt)
    back = read_groundtruth(tmp_path / GROUNDTRUTH_TXT)
    assert back.dtype == POSE_DTYPE and back.shape == gt.shape
    np.testing.assert_allclose(back["t"], gt["t"], rtol=0, atol=T_ATOL)
    for k in POSE_DTYPE.names[1:]:
        np.testing.assert_allclose(back[k], gt[k], rtol=0, atol=1e-15)  # re-normalised unit quaternions


def test_groundtruth_quaternion_normalised_within_tolerance(tmp_path):
    write_lines(tmp_path / GROUNDTRUTH_TXT, ["1.0 0 0 0 0 0 0 1.0005", "2.0 0 0 0 0.6 0 0 0.8"])
    gt = read_groundtruth(tmp_path / GROUNDTRUTH_TXT)
    q = np.stack([gt[k] for k in ("qx", "qy", "qz", "qw")], axis=1)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(q[0], [0, 0, 0, 1], atol=1e-15)


def test_comments_blank_lines_and_crlf(tmp_path):
    lines = event_lines(30)
    body = ["# t x y p", ""] + lines[:10] + ["  ", "# a comment"] + lines[10:] + [""]
    write_lines(tmp_path / EVENTS_TXT, body, eol="\r\n")
    for batch in (7, 1_000_000):
        ev = read_all(tmp_path / EVENTS_TXT, batch_events=batch)
        assert ev.shape == (30,)
        assert ev["t"][0] == float(lines[0].split()[0])


def test_last_line_without_newline_is_accepted(tmp_path):
    lines = event_lines(12)
    write_lines(tmp_path / EVENTS_TXT, lines, final_newline=False)
    assert read_all(tmp_path / EVENTS_TXT, batch_events=5).shape == (12,)


# ---------------------------------------------------------------------------------------------
# Malformed text: each case at every line of a file read in small blocks (so the bad line falls
# on block and batch boundaries too), and in one block.

N_LINES = 40


def _prev_t(lines, k):
    return float(lines[k - 2].split()[0])


def t_of(lines, k):
    """The t column of line k (1-based)."""
    return lines[k - 1].split()[0]


MALFORMED = {
    # kind: (rewrite line k (1-based) of lines, expected message fragment)
    "three columns": (lambda lines, k: " ".join(lines[k - 1].split()[:3]), "got 3 columns"),
    "five columns": (lambda lines, k: lines[k - 1] + " 1", "got 5 columns"),
    "not a number": (lambda lines, k: t_of(lines, k) + " abc 31 1", "column 2 (x): cannot read 'abc' as a number"),
    "nan time": (lambda lines, k: "nan 61 31 1", "t is nan; expected finite"),
    "inf x": (lambda lines, k: t_of(lines, k) + " inf 31 1", "x is inf; expected an integer pixel column"),
    "polarity 2": (lambda lines, k: lines[k - 1][:-1] + "2", "polarity p = 2; expected 0 or 1"),
    "x outside": (
        lambda lines, k: t_of(lines, k) + " 240 31 1",
        "x = 240 is outside the 240x180 sensor; expected 0 <= x < 240",
    ),
    "y outside": (
        lambda lines, k: t_of(lines, k) + " 61 180 1",
        "y = 180 is outside the 240x180 sensor; expected 0 <= y < 180",
    ),
    "x negative": (lambda lines, k: t_of(lines, k) + " -1 31 1", "x = -1; expected a pixel column >= 0"),
    "y fractional": (lambda lines, k: t_of(lines, k) + " 61 31.5 1", "y = 31.5; expected an integer pixel row"),
    "time backwards": (
        lambda lines, k: f"{_prev_t(lines, k) - 1e-3:.9f} 61 31 1",
        "goes back in time from t = {prev:.9f} s at line {prev_line}; expected non-decreasing",
    ),
}


@pytest.mark.parametrize("batch_events", [7, 1_000_000])
@pytest.mark.parametrize("kind", sorted(MALFORMED))
def test_malformed_event_line_is_reported_at_its_line(tmp_path, kind, batch_events):
    rewrite, fragment = MALFORMED[kind]
    base = event_lines(N_LINES)
    first = 2 if kind == "time backwards" else 1
    for k in range(first, N_LINES + 1):
        lines = list(base)
        lines[k - 1] = rewrite(lines, k)
        path = write_lines(tmp_path / EVENTS_TXT, lines)
        with pytest.raises(RecordingError) as err:
            read_all(path, width=240, height=180, batch_events=batch_events)
        expected = fragment.format(prev=_prev_t(base, k) if k > 1 else 0.0, prev_line=k - 1)
        assert str(err.value).startswith(f"{path}:{k}: "), (k, str(err.value))
        assert expected in str(err.value), (k, str(err.value))


def test_error_line_numbers_count_comments_and_blank_lines(tmp_path):
    lines = event_lines(20)
    lines[14] = lines[14][:-1] + "2"
    body = ["# header", ""] + lines[:5] + ["# mid", "", ""] + lines[5:]
    path = write_lines(tmp_path / EVENTS_TXT, body)
    for batch in (3, 1_000_000):
        with pytest.raises(RecordingError, match=rf"{EVENTS_TXT}:{2 + 15 + 3}: polarity p = 2"):
            read_all(path, batch_events=batch)


def test_pixel_range_without_sensor_size_is_uint16(tmp_path):
    lines = event_lines(5)
    lines[2] = lines[2].split()[0] + " 65536 3 1"
    path = write_lines(tmp_path / EVENTS_TXT, lines)
    with pytest.raises(RecordingError, match=r":3: x = 65536; expected 0 <= x < 65536"):
        read_all(path)
    lines[2] = lines[2].split()[0] + " 65535 300 1"
    assert read_all(write_lines(path, lines))["x"][2] == 65535  # no sensor given: any uint16


@pytest.mark.parametrize("tail,fragment", [("43.60", "got 1 columns"), ("43.605033000 105 15", "got 3 columns")])
def test_truncated_last_line_is_named(tmp_path, tail, fragment):
    lines = event_lines(10) + [tail]
    path = write_lines(tmp_path / EVENTS_TXT, lines, final_newline=False)
    for batch in (4, 1_000_000):
        with pytest.raises(RecordingError) as err:
            read_all(path, batch_events=batch)
        msg = str(err.value)
        assert msg.startswith(f"{path}:11: ") and fragment in msg, msg
        assert msg.endswith("(the last line has no newline: is the file truncated?)"), msg


def test_missing_and_unknown_files(tmp_path):
    with pytest.raises(RecordingError, match="nope.txt: no such events file"):
        read_events(tmp_path / "nope.txt")
    with pytest.raises(RecordingError, match=r"unknown events format '\.h5'"):
        read_events(tmp_path / "events.h5")
    for reader in (read_imu, read_groundtruth):
        with pytest.raises(RecordingError, match=r"missing\.txt: cannot read"):
            reader(tmp_path / "missing.txt")
    with pytest.raises(ValueError):
        read_events(tmp_path / "nope.txt", batch_events=0)


# ---------------------------------------------------------------------------------------------
# Malformed npz


def savez(path: Path, **arrays) -> Path:
    np.savez(path, **arrays)
    return path


def npz_arrays(n: int = 20) -> dict[str, np.ndarray]:
    ev = random_events(n, seed=5)
    return {k: ev[k].copy() for k in ("t", "x", "y", "p")}


@pytest.mark.parametrize("index", [3, 7, 13])  # within the first batch of 7, on a boundary, inside a later one
def test_npz_time_backwards_within_and_across_batches(tmp_path, index):
    a = npz_arrays()
    a["t"][index] = a["t"][index - 1] - 1e-3
    path = savez(tmp_path / EVENTS_NPZ, **a)
    expected = rf"\[event {index}\]: t = .* goes back in time .* at event {index - 1}; expected non-decreasing"
    with pytest.raises(RecordingError, match=expected):
        read_all(path, batch_events=7)


@pytest.mark.parametrize(
    "field,value,fragment",
    [("p", 2, "polarity p = 2; expected 0 or 1"), ("x", 240, "x = 240 is outside the 240x180 sensor"),
     ("y", 180, "y = 180 is outside"), ("t", np.nan, "t is nan; expected finite seconds")],
)
def test_npz_bad_values_name_the_event(tmp_path, field, value, fragment):
    a = npz_arrays()
    a[field][11] = value
    path = savez(tmp_path / EVENTS_NPZ, **a)
    with pytest.raises(RecordingError) as err:
        read_all(path, width=240, height=180, batch_events=5)
    assert str(err.value).startswith(f"{path} [event 11]: ") and fragment in str(err.value), str(err.value)


def test_npz_structure_errors(tmp_path):
    a = npz_arrays()
    no_p = {k: v for k, v in a.items() if k != "p"}
    with pytest.raises(RecordingError, match=r"\[p\]: array missing; expected arrays t, x, y, p"):
        read_all(savez(tmp_path / "a.npz", **no_p))
    with pytest.raises(RecordingError, match=r"\[t\]: dtype int64; expected float64 seconds"):
        read_all(savez(tmp_path / "b.npz", **{**a, "t": np.arange(20, dtype=np.int64)}))
    with pytest.raises(RecordingError, match=r"\[y\]: 19 values but t has 20"):
        read_all(savez(tmp_path / "c.npz", **{**a, "y": a["y"][:19]}))
    (tmp_path / "d.npz").write_text("43.5 1 2 1\n")
    with pytest.raises(RecordingError, match=r"d\.npz: not a valid \.npz"):
        read_all(tmp_path / "d.npz")
    good = savez(tmp_path / "e.npz", **a)
    (tmp_path / "f.npz").write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(RecordingError, match=r"f\.npz"):
        read_all(tmp_path / "f.npz")


# ---------------------------------------------------------------------------------------------
# Malformed IMU and ground truth


@pytest.mark.parametrize(
    "line,fragment",
    [("10.02 0 0 9.81 0 0", "got 6 columns"), ("10.02 0 0 nan 0 0 0", "az is nan; expected finite"),
     ("10.01 0 0 9.81 0 0 0", "is not after t = 10.010000000 s at line 3; expected strictly increasing")],
)
def test_imu_errors_name_the_line(tmp_path, line, fragment):
    lines = ["# t ax ay az gx gy gz", "10.00 0 0 9.81 0 0 0", "10.01 0 0 9.81 0 0 0", line, "10.03 0 0 9.81 0 0 0"]
    path = write_lines(tmp_path / IMU_TXT, lines)
    with pytest.raises(RecordingError) as err:
        read_imu(path)
    assert str(err.value).startswith(f"{path}:4: ") and fragment in str(err.value), str(err.value)


@pytest.mark.parametrize(
    "line,fragment",
    [("2.0 0 0 0 0 0 1", "got 7 columns"), ("2.0 0 0 0 0 0 0 1.1", "|q| = 1.1; expected a unit quaternion"),
     ("1.0 0 0 0 0 0 0 1", "is not after"), ("2.0 0 inf 0 0 0 0 1", "py is inf")],
)
def test_groundtruth_errors_name_the_line(tmp_path, line, fragment):
    path = write_lines(tmp_path / GROUNDTRUTH_TXT, ["1.0 0 0 0 0 0 0 1", line])
    with pytest.raises(RecordingError) as err:
        read_groundtruth(path)
    assert str(err.value).startswith(f"{path}:2: ") and fragment in str(err.value), str(err.value)


@pytest.mark.parametrize("quat", [False, True])
def test_timed_table_order_is_checked_across_blocks(tmp_path, quat):
    # read_imu/read_groundtruth parse 8 MiB blocks; small blocks put every line on or near a boundary.
    from nvbm.messages.formats.ecd import IMU_COLUMNS, POSE_COLUMNS, _read_timed_table

    columns, dtype = (POSE_COLUMNS, POSE_DTYPE) if quat else (IMU_COLUMNS, IMU_DTYPE)
    rest = " 0 0 0 0 0 0 1" if quat else " 0 0 9.81 0 0 0"
    base = [f"{1.0 + 0.01 * i:.2f}{rest}" for i in range(30)]
    good = _read_timed_table(write_lines(tmp_path / "a.txt", base), columns, dtype, quat=quat, block_bytes=64)
    assert good.shape == (30,)
    for k in range(2, 31):
        lines = list(base)
        lines[k - 1] = lines[k - 2]
        path = write_lines(tmp_path / "a.txt", lines)
        expected = rf"a\.txt:{k}: t = .* is not after .* at line {k - 1}; expected strictly"
        with pytest.raises(RecordingError, match=expected):
            _read_timed_table(path, columns, dtype, quat=quat, block_bytes=64)


# ---------------------------------------------------------------------------------------------
# Writers check the contract


@pytest.mark.parametrize("writer_cls,name", [(EventsTxtWriter, EVENTS_TXT), (EventsNpzWriter, EVENTS_NPZ)])
def test_writers_reject_going_back_in_time_and_bad_events(tmp_path, writer_cls, name):
    ev = random_events(30)
    with writer_cls(tmp_path / name) as w:
        w.write(ev[10:20])
        with pytest.raises(RecordingError, match=r"\[event 10\]: t = .* goes back in time"):
            w.write(ev[:10])  # before the last event written
        back = ev[20:30].copy()
        back["t"][4] = back["t"][3] - 1.0
        with pytest.raises(RecordingError, match=r"\[event 14\]: t = .* goes back in time"):
            w.write(back)  # within a chunk
        bad_p = ev[20:30].copy()
        bad_p["p"][2] = 2
        with pytest.raises(RecordingError, match=r"\[event 12\]: polarity p = 2"):
            w.write(bad_p)
        with pytest.raises(RecordingError, match="expected a 1-D array with fields t x y p"):
            w.write(np.zeros((3, 4)))
        w.write(ev[20:30])
    # nothing already written is lost by a rejected chunk
    assert_events_equal(read_all(tmp_path / name), ev[10:30], T_ATOL)


def test_imu_and_groundtruth_writers_check_the_contract(tmp_path):
    imu = random_imu(10)
    imu["t"][5] = imu["t"][4]
    with pytest.raises(RecordingError, match=r"\[row 5\]: t = .* expected strictly increasing"):
        write_imu_txt(tmp_path / IMU_TXT, imu)
    gt = random_poses(5)
    gt["qw"][3] += 0.5
    with pytest.raises(RecordingError, match=r"\[row 3\]: quaternion norm"):
        write_groundtruth_txt(tmp_path / GROUNDTRUTH_TXT, gt)


# ---------------------------------------------------------------------------------------------
# The real clip and recording folders


@pytest.fixture
def ecd_copy(tmp_path) -> Path:
    if not ECD.is_dir():
        pytest.fail(f"the shared ECD clip is missing: expected {ECD}")
    folder = tmp_path / "ecd"
    folder.mkdir()
    for name in (EVENTS_TXT, CALIB_TXT):
        shutil.copy(ECD / name, folder / name)
    return folder


def test_real_ecd_clip_reads_correctly():
    ev = read_all(ECD / EVENTS_TXT, width=240, height=180)
    assert ev.shape == (30000,)
    assert (ev["t"][0], ev["x"][0], ev["y"][0], ev["p"][0]) == (43.499029, 61, 31, 1)
    assert (ev["t"][-1], ev["x"][-1], ev["y"][-1], ev["p"][-1]) == (43.605033, 105, 153, 0)  # the file's last line
    assert ev["x"].max() < 240 and ev["y"].max() < 180
    assert np.all(np.diff(ev["t"]) >= 0)
    assert set(np.unique(ev["p"])) == {0, 1}
    assert_events_equal(read_all(ECD / EVENTS_TXT, batch_events=7), ev)


def test_open_recording_ecd_with_rig_file_without_camera(ecd_copy, tmp_path):
    rig_path = tmp_path / "rigs" / RIG_TOML
    rig_path.parent.mkdir()
    rig_path.write_text(RIG_WITHOUT_CAMERA)
    rec = open_recording(ecd_copy, rig=rig_path)
    assert isinstance(rec, Recording)
    cam = rec.rig.camera
    assert (cam.width, cam.height) == (240, 180)  # from the recording's calib.txt
    assert cam.fx == pytest.approx(199.092366542, abs=1e-12)
    assert rec.events_path == ecd_copy / EVENTS_TXT
    assert rec.imu_path is None and rec.groundtruth_path is None
    assert rec.imu().dtype == IMU_DTYPE and rec.imu().shape == (0,)
    assert rec.groundtruth() is None
    assert rec.duration_s() == (43.499029, 43.605033)
    assert sum(b.shape[0] for b in rec.events(batch_events=4096)) == 30000


def test_open_recording_ecd_rig_in_folder_and_rig_object(ecd_copy, paper_rig):
    with pytest.raises(RecordingError, match=r"calib\.txt but no rig\.toml.*--rig"):
        open_recording(ecd_copy)
    (ecd_copy / RIG_TOML).write_text(RIG_WITHOUT_CAMERA)
    assert open_recording(ecd_copy).rig.camera.width == 240
    rig = paper_rig.with_camera(load_calib_txt(ecd_copy / CALIB_TXT))
    rec = open_recording(ecd_copy, rig=rig)
    assert rec.rig is rig
    assert sum(b.shape[0] for b in rec.events()) == 30000


def test_events_are_checked_against_the_rig_sensor(ecd_copy, paper_rig):
    cam = load_calib_txt(ecd_copy / CALIB_TXT, width=100, height=100)
    rec = open_recording(ecd_copy, rig=paper_rig.with_camera(cam))
    ev = read_all(ECD / EVENTS_TXT)
    first_bad = int(np.argmax((ev["x"] >= 100) | (ev["y"] >= 100)))
    with pytest.raises(RecordingError, match=rf"{EVENTS_TXT}:{first_bad + 1}: . = \d+ is outside the 100x100 sensor"):
        for _ in rec.events(batch_events=1000):
            pass


def test_open_recording_errors(tmp_path, paper_rig):
    with pytest.raises(RecordingError, match="no such recording folder"):
        open_recording(tmp_path / "absent")
    with pytest.raises(RecordingError, match=r"no rig\.toml"):
        open_recording(tmp_path)
    paper_rig.save(tmp_path / RIG_TOML)
    with pytest.raises(RecordingError, match=r"no events; looked for events\.txt and events\.npz"):
        open_recording(tmp_path)


@pytest.mark.parametrize("fmt", ["txt", "npz"])
def test_write_recording_round_trip_streaming_chunks(tmp_path, paper_rig, fmt):
    ev = random_events(400, width=640, height=480)
    imu, gt = random_imu(), random_poses()
    chunks = (ev[i : i + 64] for i in range(0, 400, 64))  # an iterable: streamed
    folder = write_recording(tmp_path / "rec", paper_rig, chunks, imu, gt, fmt=fmt)
    rec = open_recording(folder)
    assert rec.rig.to_toml() == paper_rig.to_toml()
    assert rec.events_path.name == (EVENTS_TXT if fmt == "txt" else EVENTS_NPZ)
    assert_events_equal(np.concatenate(list(rec.events(batch_events=50))), ev, T_ATOL)
    np.testing.assert_allclose(rec.imu()["ax"], imu["ax"], rtol=0, atol=0)
    np.testing.assert_allclose(rec.groundtruth()["px"], gt["px"], rtol=0, atol=0)
    first, last = rec.duration_s()
    assert first == pytest.approx(ev["t"][0], abs=T_ATOL) and last == pytest.approx(ev["t"][-1], abs=T_ATOL)


def test_write_recording_refuses_to_overwrite_and_replaces_cleanly(tmp_path, paper_rig):
    ev = random_events(50, width=640, height=480)
    folder = write_recording(tmp_path / "rec", paper_rig, ev, random_imu(), None)
    with pytest.raises(RecordingError, match=r"already holds a recording \(events\.txt, imu\.txt, rig\.toml\)"):
        write_recording(folder, paper_rig, ev, None, None, fmt="npz")
    write_recording(folder, paper_rig, ev[:20], None, random_poses(), fmt="npz", overwrite=True)
    assert sorted(p.name for p in folder.iterdir()) == [EVENTS_NPZ, GROUNDTRUTH_TXT, RIG_TOML]
    rec = open_recording(folder)
    assert rec.imu_path is None and rec.imu().shape == (0,)
    assert_events_equal(np.concatenate(list(rec.events())), ev[:20])


def test_duration_reads_only_the_ends(tmp_path, paper_rig):
    lines = event_lines(30)
    body = ["# t x y p"] + lines + ["", "# end"]
    write_lines(tmp_path / EVENTS_TXT, body)
    paper_rig.save(tmp_path / RIG_TOML)
    rec = open_recording(tmp_path)
    assert rec.duration_s() == (float(lines[0].split()[0]), float(lines[-1].split()[0]))
    # A truncated tail does not hide the last whole event; reading reports it.
    write_lines(tmp_path / EVENTS_TXT, body[:-2] + ["43.9 12"], final_newline=False)
    assert rec.duration_s()[1] == float(lines[-1].split()[0])
    ev = random_events(1000, width=640, height=480)
    for save in (np.savez, np.savez_compressed):
        (tmp_path / EVENTS_TXT).unlink(missing_ok=True)
        save(tmp_path / EVENTS_NPZ, t=ev["t"], x=ev["x"], y=ev["y"], p=ev["p"])
        assert open_recording(tmp_path).duration_s() == (ev["t"][0], ev["t"][-1])


def test_duration_of_a_recording_without_events_is_an_error(tmp_path, paper_rig):
    write_lines(tmp_path / EVENTS_TXT, ["# t x y p"])
    paper_rig.save(tmp_path / RIG_TOML)
    rec = open_recording(tmp_path)
    assert read_all(rec.events_path).shape == (0,)  # an empty stream is valid
    with pytest.raises(RecordingError, match=r"events\.txt: no events; expected lines 't x y p'"):
        rec.duration_s()


# ---------------------------------------------------------------------------------------------
# #14 item 11: BOM, the out-of-order line; item 10: a folder that cannot be read


def test_utf8_bom_at_the_start_of_text_files_is_accepted(tmp_path, paper_rig):
    bom = b"\xef\xbb\xbf"
    ev = random_events(30, width=640, height=480)
    write_events_txt(tmp_path / EVENTS_TXT, ev)
    imu, poses = random_imu(), random_poses()
    write_imu_txt(tmp_path / IMU_TXT, imu)
    write_groundtruth_txt(tmp_path / GROUNDTRUTH_TXT, poses)
    for name in (EVENTS_TXT, IMU_TXT, GROUNDTRUTH_TXT):
        p = tmp_path / name
        p.write_bytes(bom + p.read_bytes())
    assert_events_equal(read_all(tmp_path / EVENTS_TXT, batch_events=7), ev, T_ATOL)
    np.testing.assert_allclose(read_imu(tmp_path / IMU_TXT)["gx"], imu["gx"])
    np.testing.assert_allclose(read_groundtruth(tmp_path / GROUNDTRUTH_TXT)["px"], poses["px"])
    paper_rig.save(tmp_path / RIG_TOML)
    assert open_recording(tmp_path).duration_s() == (ev["t"][0], ev["t"][-1])
    # only at the start: a BOM later in the file is an odd byte at its line
    (tmp_path / "late.txt").write_bytes(b"1.0 0 0 9.81 0 0 0\n" + bom + b"1.1 0 0 9.81 0 0 0\n")
    with pytest.raises(RecordingError, match=r"late\.txt:2: column 1 \(t\): cannot read"):
        read_imu(tmp_path / "late.txt")


def test_a_time_that_jumps_ahead_is_blamed_not_the_line_after_it(tmp_path):
    """Weighed inside a parse block (8 MiB: the neighbours of a line are in its block but at a block's edge)."""
    lines = event_lines(40)
    lines[9] = f"{float(lines[9].split()[0]) + 100.0:.9f} 1 1 1"  # line 10 jumps ahead; 11 is in order
    p = write_lines(tmp_path / "events.txt", lines)
    t10 = lines[9].split()[0]
    with pytest.raises(RecordingError, match=rf"events\.txt:10: t = {t10} s is out of order: later than .* at line 11"):
        read_all(p)


def test_a_time_that_jumps_back_is_blamed_on_its_own_line(tmp_path):
    lines = event_lines(40)
    lines[9] = f"{float(lines[0].split()[0]) - 1.0:.9f} 1 1 1"  # line 10 jumps back below line 9
    with pytest.raises(RecordingError, match=r"events\.txt:10: t = .* goes back in time from .* at line 9"):
        read_all(write_lines(tmp_path / "events.txt", lines))


def test_an_imu_time_that_jumps_ahead_is_blamed(tmp_path):
    imu = random_imu(20)
    imu["t"][5] += 50.0  # line 6
    rows = [" ".join(repr(float(v)) for v in imu[k].tolist()) for k in range(20)]
    p = write_lines(tmp_path / "imu.txt", ["# t ax ay az gx gy gz"] + rows)
    with pytest.raises(RecordingError, match=r"imu\.txt:7: t = 60\.025000000 s is out of order: later than t = 10\.030000000 s at line 8"):
        read_imu(p)


def test_a_recording_folder_that_cannot_be_read_is_a_recording_error(tmp_path, paper_rig, monkeypatch, capsys):
    """A folder of mode 000: a non-root user's stat of anything inside fails with EACCES (root,
    which runs the tests, reads it anyway, so the failure is injected where the OS raises it)."""
    import errno
    import os
    import pathlib

    from nvbm.cli import main

    rec = write_recording(tmp_path / "rec", paper_rig, random_events(20, width=640, height=480), random_imu(), None)
    real_stat = pathlib.Path.stat

    def stat(self, *a, **kw):
        if str(self).startswith(str(rec) + os.sep):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))
        return real_stat(self, *a, **kw)

    monkeypatch.setattr(pathlib.Path, "stat", stat)
    with pytest.raises(RecordingError, match=r"rec/calib\.txt: cannot read \(Permission denied\)"):
        open_recording(rec)
    assert main(["-q", "run", str(rec), "--out", str(tmp_path / "out"), "--no-plots"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"nvbm: error: {rec}/metadata.yaml: cannot read (Permission denied)"]


def test_multi_line_library_messages_become_one_line(tmp_path, paper_rig, capsys):
    """A broken metadata.yaml of a ROS 2 bag: the YAML parser's report spans 6 lines with a caret."""
    from nvbm.cli import main

    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: [\n  x: 1\n")
    paper_rig.save(tmp_path / "rig.toml")
    assert main(["-q", "run", str(bag), "--rig", str(tmp_path / "rig.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("nvbm: error: ") and "metadata.yaml" in err, err


def test_zenoh_json5_errors_are_one_line(tmp_path):
    from nvbm.messages.errors import NvbmError
    from nvbm.messages.transport import make_config

    p = tmp_path / "bad.json5"
    p.write_text('{ mode: "peer",\n  listen: { endpoints: [ }\n}\n')
    with pytest.raises(NvbmError) as exc:
        make_config(p)
    text = str(exc.value)
    assert "\n" not in text and text.startswith(f"{p}: invalid zenoh JSON5 config"), text
    assert "endpoints" in text  # the offending line is kept, the caret drawing dropped


def test_a_corrupt_compressed_npz_is_a_recording_error(tmp_path):
    """Found by `make fuzz`: a damaged deflate stream raised zlib.error out of the reader."""
    np.savez_compressed(tmp_path / "events.npz", **npz_arrays(200))
    data = bytearray((tmp_path / "events.npz").read_bytes())
    with zipfile.ZipFile(tmp_path / "events.npz") as zf:
        info = zf.getinfo("x.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    for k in range(start + 10, start + 40):
        data[k] ^= 0x5A
    (tmp_path / "events.npz").write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=r"events\.npz \[x\]: (read failed|not a readable \.npy array)"):
        read_all(tmp_path / "events.npz")
