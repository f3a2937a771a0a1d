"""Property: every reader, given anything, returns a valid value or raises one NvbmError.

Readers of ``events.txt``, ``events.npz``, ``imu.txt``, ``groundtruth.txt``, ``rig.toml`` and
``calib.txt`` (and the recording's time span and the run's whole-recording checks on top of
them) are fed arbitrary bytes and structure-aware mutations of valid files: lines swapped,
dropped, duplicated; numbers replaced by NaN, inf, huge or malformed ones; columns added or
removed; times unsorted; a byte-order mark; truncation; odd bytes; npz members of the wrong
dtype, shape or length, missing, or corrupted. The outcome is either a value that meets the
reader's contract or an NvbmError whose message is one non-empty line -- never another
exception, never a hang (a watchdog fails an example that runs over WATCHDOG_S).

Examples per test: the "ci" profile of tests/conftest.py (50, derandomized) in ``make test``;
``make fuzz`` runs thousands.
"""

from __future__ import annotations

import io
import math
import signal
import tempfile
import warnings
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from nvbm.messages.errors import NvbmError
from nvbm.messages.events import EVENT_DTYPE, IMU_DTYPE, POSE_DTYPE
from nvbm.messages.formats.checks import QUAT_NORM_TOL
from nvbm.messages.formats.ecd import read_groundtruth, read_imu
from nvbm.messages.recording import open_recording, read_events
from nvbm.messages.rig import MAX_SENSOR_PX, Camera, CameraImu, ImuNoise, Landmark, Rig, load_calib_txt, load_rig
from nvbm.messages.validate import check_for_run

pytestmark = pytest.mark.property

#: A single example must end within this (s); the inputs are at most a few kB.
WATCHDOG_S = 30
WIDTH, HEIGHT = 64, 48


@contextmanager
def watchdog(seconds: int = WATCHDOG_S):
    """Fail (not hang) when the body runs longer than ``seconds`` (SIGALRM, main thread)."""

    def expired(signum, frame):
        raise TimeoutError(f"a reader ran over {seconds} s: a hang")

    old = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def outcome(fn):
    """``fn()``'s value, or None when it raised an NvbmError with a one-line, non-empty message.
    Any other exception propagates (and fails the property), and so does a warning: a reader
    says what is wrong in its error, not in numpy or Python warnings."""
    with watchdog(), warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            return fn()
        except NvbmError as exc:
            text = str(exc)
            assert text.strip() and "\n" not in text and "\r" not in text, repr(text)
            return None


# ---------------------------------------------------------------------------------------------
# Mutations of text tables (lines of bytes)

#: Tokens a field is replaced by: non-finite, huge, tiny, malformed, empty, other scripts.
ODD_TOKENS = [
    b"nan", b"NaN", b"-nan", b"inf", b"-inf", b"Infinity", b"1e308", b"1e309", b"-1e309", b"1e-400", b"-0",
    b"99999999999999999999999", b"-1", b"65536", b"0x10", b"1_0", b"1,5", b"+", b"-", b".", b"e5", b"1e",
    b"", b"#", b"\xef\xbb\xbf1", b"\xff", b"\x00", b"\xd9\xa3", b"1.5", b"2", b"True",
]
ODD_BYTES = [b"\x00", b"\xff", b"\r", b"\t", b"\x0b", b"\x0c", b"\xe2\x80\xa8", b"\xef\xbb\xbf", b"#", b"\n", b" "]


def mutate_lines(data: bytes, ops: list[tuple[str, int, int, bytes]]) -> bytes:
    """Apply ``ops`` (name, two positions, a token) to the lines of ``data`` in order."""
    lines = data.split(b"\n")
    for name, a, b, tok in ops:
        n = len(lines)
        i, j = a % n, b % n
        if name == "swap":
            lines[i], lines[j] = lines[j], lines[i]
        elif name == "drop" and n > 1:
            del lines[i]
        elif name == "duplicate":
            lines.insert(i, lines[j])
        elif name == "field":  # replace one field by an odd token
            fields = lines[i].split()
            if fields:
                fields[b % len(fields)] = tok
                lines[i] = b" ".join(fields)
        elif name == "drop_field":
            fields = lines[i].split()
            if fields:
                del fields[b % len(fields)]
                lines[i] = b" ".join(fields)
        elif name == "add_field":
            lines[i] = lines[i] + b" " + (tok or b"0")
        elif name == "unsort":  # a time from elsewhere, or a jump ahead/back
            fields = lines[i].split()
            if fields:
                fields[0] = (lines[j].split() or [b"0"])[0] if b % 3 else str(float(b % 1000) - 500.0).encode()
                lines[i] = b" ".join(fields)
        elif name == "insert_line":
            lines.insert(i, tok)
        elif name == "comment":
            lines.insert(i, b"# " + tok)
        elif name == "bom":
            lines[0] = b"\xef\xbb\xbf" + lines[0]
        elif name == "crlf":
            lines = [ln + b"\r" for ln in lines]
        elif name == "byte":  # an odd byte somewhere in a line
            ln = lines[i]
            k = b % (len(ln) + 1)
            lines[i] = ln[:k] + ODD_BYTES[b % len(ODD_BYTES)] + ln[k:]
        elif name == "truncate":
            joined = b"\n".join(lines)
            lines = joined[: b % (len(joined) + 1)].split(b"\n")
    return b"\n".join(lines)


MUTATION_NAMES = ["swap", "drop", "duplicate", "field", "drop_field", "add_field", "unsort", "insert_line",
                  "comment", "bom", "crlf", "byte", "truncate"]
mutations = st.lists(
    st.tuples(st.sampled_from(MUTATION_NAMES), st.integers(0, 10_000), st.integers(0, 10_000),
              st.sampled_from(ODD_TOKENS)),
    min_size=1, max_size=5,
)


def _times(n: int, strict: bool):
    steps = st.floats(1e-6 if strict else 0.0, 2.0, allow_nan=False)
    return st.tuples(st.floats(-10.0, 1e4, allow_nan=False), st.lists(steps, min_size=n, max_size=n)).map(
        lambda a: np.round(a[0] + np.cumsum([0.0] + a[1][:-1]) if n else np.empty(0), 6))


@st.composite
def events_text(draw) -> bytes:
    n = draw(st.integers(0, 25))
    t = draw(_times(n, strict=False))
    xs = draw(st.lists(st.integers(0, WIDTH - 1), min_size=n, max_size=n))
    ys = draw(st.lists(st.integers(0, HEIGHT - 1), min_size=n, max_size=n))
    ps = draw(st.lists(st.integers(0, 1), min_size=n, max_size=n))
    return "".join(f"{ti:.9f} {x} {y} {p}\n" for ti, x, y, p in zip(t, xs, ys, ps)).encode()


def _table_text(rows: np.ndarray) -> bytes:
    return "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in rows).encode()


@st.composite
def imu_text(draw) -> bytes:
    n = draw(st.integers(0, 20))
    t = draw(_times(n, strict=True))
    vals = draw(st.lists(st.floats(-50, 50, allow_nan=False), min_size=6 * n, max_size=6 * n))
    return _table_text(np.column_stack([t, np.reshape(vals, (n, 6))]) if n else np.empty((0, 7)))


@st.composite
def groundtruth_text(draw) -> bytes:
    n = draw(st.integers(0, 20))
    t = draw(_times(n, strict=True))
    p = np.reshape(draw(st.lists(st.floats(-100, 100, allow_nan=False), min_size=3 * n, max_size=3 * n)), (n, 3))
    q = np.reshape(draw(st.lists(st.floats(-1, 1, allow_nan=False), min_size=4 * n, max_size=4 * n)), (n, 4))
    q = np.where(np.linalg.norm(q, axis=1, keepdims=True) > 0.1, q, [0.0, 0.0, 0.0, 1.0])
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return _table_text(np.column_stack([t, p, q]) if n else np.empty((0, 8)))


def text_input(valid):
    """Arbitrary bytes, or a valid table mutated."""
    return st.one_of(
        st.binary(max_size=600),
        st.tuples(valid, mutations).map(lambda a: mutate_lines(a[0], a[1])),
    )


# ---------------------------------------------------------------------------------------------
# What a successful read must satisfy


def assert_valid_events(batches: list[np.ndarray], batch_events: int, width, height) -> None:
    for k, b in enumerate(batches):
        assert b.dtype == EVENT_DTYPE and b.ndim == 1
        assert b.shape[0] == batch_events or k == len(batches) - 1
    ev = np.concatenate(batches) if batches else np.empty(0, EVENT_DTYPE)
    assert np.all(np.isfinite(ev["t"])) and np.all(np.diff(ev["t"]) >= 0)
    assert np.all(np.isin(ev["p"], (0, 1)))
    if width is not None:
        assert np.all(ev["x"] < width) and np.all(ev["y"] < height)


def assert_valid_table(arr: np.ndarray, dtype: np.dtype, quat: bool) -> None:
    assert arr.dtype == dtype and arr.ndim == 1
    rows = np.stack([arr[k] for k in dtype.names], -1).reshape(-1, len(dtype.names))
    assert np.all(np.isfinite(rows)) and np.all(np.diff(arr["t"]) > 0)
    if quat and arr.shape[0]:
        np.testing.assert_allclose(np.linalg.norm(rows[:, -4:], axis=1), 1.0, atol=1e-12)


def _with_file(name: str, data: bytes, fn):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / name
        path.write_bytes(data)
        return fn(path)


# ---------------------------------------------------------------------------------------------
# Text readers


@given(data=text_input(events_text()), batch_events=st.sampled_from([1, 3, 1000]),
       sized=st.booleans())
def test_events_txt_gives_events_or_one_error(data, batch_events, sized):
    width, height = (WIDTH, HEIGHT) if sized else (None, None)

    def read(path):
        return outcome(lambda: list(read_events(path, width=width, height=height, batch_events=batch_events)))

    batches = _with_file("events.txt", data, read)
    if batches is not None:
        assert_valid_events(batches, batch_events, width, height)


@given(data=text_input(imu_text()))
def test_imu_txt_gives_samples_or_one_error(data):
    imu = _with_file("imu.txt", data, lambda p: outcome(lambda: read_imu(p)))
    if imu is not None:
        assert_valid_table(imu, IMU_DTYPE, quat=False)


@given(data=text_input(groundtruth_text()))
@example(data=b"0\t0\t0\t0\t1e200\t0\t0\t0")  # found by `make fuzz`: |q| overflowed with a numpy warning
def test_groundtruth_txt_gives_poses_or_one_error(data):
    gt = _with_file("groundtruth.txt", data, lambda p: outcome(lambda: read_groundtruth(p)))
    if gt is not None:
        assert_valid_table(gt, POSE_DTYPE, quat=True)


def test_groundtruth_tolerance_is_what_the_contract_says():
    """The quaternion check the property relies on: within QUAT_NORM_TOL of 1, then normalised."""
    assert 0 < QUAT_NORM_TOL < 0.01


RIG = Rig(
    camera=Camera(WIDTH, HEIGHT, 50.0, 50.0, WIDTH / 2, HEIGHT / 2, (0.01, 0.0, 0.0, 0.0, 0.0)),
    camera_imu=CameraImu(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), np.zeros(3), 0.0032),
    imu=ImuNoise(200.0, 1.2e-4, 5.9e-4, 1.0e-5, 1.0e-4),
    landmarks=tuple(Landmark(i + 1, f, np.array([0.3 * i, -0.2 * i, 1.0 + 0.1 * i]))
                    for i, f in enumerate((200.0, 300.0, 400.0, 600.0))),
)


@given(events=text_input(events_text()), imu=text_input(imu_text()), estimators=st.sampled_from([(), ("tdkf",)]),
       allow_gaps=st.booleans())
def test_recording_span_and_run_checks_give_a_recording_or_one_error(events, imu, estimators, allow_gaps):
    """Open, time span (reads only the file's ends: its own parser), the run's checks, the stream."""
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d)
        (folder / "events.txt").write_bytes(events)
        (folder / "imu.txt").write_bytes(imu)

        def run():
            rec = open_recording(folder, RIG)
            assert all(math.isfinite(t) for t in rec.duration_s())
            checked = check_for_run(rec, estimators, allow_gaps=allow_gaps)
            return list(checked.events(batch_events=4))

        batches = outcome(run)
    if batches is not None:
        assert_valid_events(batches, 4, WIDTH, HEIGHT)


# ---------------------------------------------------------------------------------------------
# events.npz


@st.composite
def npz_arrays(draw) -> dict[str, np.ndarray]:
    n = draw(st.integers(0, 20))
    t = np.asarray(draw(_times(n, strict=False)), dtype=np.float64)
    arrays = {
        "t": t,
        "x": np.asarray(draw(st.lists(st.integers(0, WIDTH - 1), min_size=n, max_size=n)), dtype=np.uint16),
        "y": np.asarray(draw(st.lists(st.integers(0, HEIGHT - 1), min_size=n, max_size=n)), dtype=np.uint16),
        "p": np.asarray(draw(st.lists(st.integers(0, 1), min_size=n, max_size=n)), dtype=np.uint8),
    }
    for _ in range(draw(st.integers(0, 3))):
        key = draw(st.sampled_from(sorted(arrays)))
        kind = draw(st.sampled_from(["dtype", "shape", "length", "drop", "value", "extra"]))
        a = arrays.get(key)
        if a is None:
            continue
        if kind == "dtype":
            with warnings.catch_warnings(), np.errstate(all="ignore"):  # lossy casts, on purpose
                warnings.simplefilter("ignore")
                arrays[key] = a.astype(draw(st.sampled_from(
                    [np.float32, np.float64, np.int8, np.int64, np.uint64, np.bool_, np.complex64, ">f8", ">u2", "U3"])))
        elif kind == "shape":
            arrays[key] = a.reshape(-1, 1) if a.size else a.reshape(0, 2)
        elif kind == "length":
            arrays[key] = a[:-1] if a.size else np.zeros(1, a.dtype)
        elif kind == "drop":
            del arrays[key]
        elif kind == "value" and a.size and a.dtype.kind in "biuf":
            b = a.astype(np.float64)
            b[draw(st.integers(0, a.size - 1))] = draw(st.sampled_from(
                [np.nan, np.inf, -np.inf, 1e300, -1.0, 65536.0, 2.0, 0.5, -1e10]))
            with np.errstate(invalid="ignore"):  # NaN cast to an integer dtype, on purpose
                arrays[key] = b if key == "t" or draw(st.booleans()) else b.astype(a.dtype, casting="unsafe")
        elif kind == "extra":
            arrays["junk"] = np.arange(3)
    return arrays


def _npz_bytes(arrays: dict[str, np.ndarray], compressed: bool) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


@st.composite
def npz_input(draw) -> bytes:
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=600))
    data = bytearray(_npz_bytes(draw(npz_arrays()), draw(st.booleans())))
    for _ in range(draw(st.integers(0, 2))):
        what = draw(st.sampled_from(["flip", "truncate", "none"]))
        if what == "flip" and data:
            data[draw(st.integers(0, len(data) - 1))] ^= draw(st.integers(1, 255))
        elif what == "truncate":
            del data[draw(st.integers(0, len(data))):]
    return bytes(data)


@given(data=npz_input(), batch_events=st.sampled_from([1, 3, 1000]))
def test_events_npz_gives_events_or_one_error(data, batch_events):
    def read(path):
        return outcome(lambda: list(read_events(path, width=WIDTH, height=HEIGHT, batch_events=batch_events)))

    batches = _with_file("events.npz", data, read)
    if batches is not None:
        assert_valid_events(batches, batch_events, WIDTH, HEIGHT)


@given(data=npz_input())
def test_npz_time_span_gives_times_or_one_error(data):
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "events.npz").write_bytes(data)
        span = outcome(lambda: open_recording(d, RIG).duration_s())
    if span is not None:
        assert len(span) == 2


def test_the_npz_mutations_reach_the_reader():
    """The strategy makes valid archives too (so the property is not only about garbage)."""
    arrays = {"t": np.array([0.0, 1.0]), "x": np.array([1, 2], np.uint16), "y": np.array([3, 4], np.uint16),
              "p": np.array([0, 1], np.uint8)}
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "events.npz"
        path.write_bytes(_npz_bytes(arrays, compressed=True))
        assert zipfile.is_zipfile(path)
        (ev,) = read_events(path, width=WIDTH, height=HEIGHT)
        np.testing.assert_array_equal(ev["x"], [1, 2])


# ---------------------------------------------------------------------------------------------
# rig.toml and calib.txt

RIG_TEXT = RIG.to_toml().encode()

#: TOML values a rig value is replaced by: wrong types, non-finite, huge, nested, empty.
ODD_VALUES = [
    b"nan", b"inf", b"-inf", b"1e309", b"0", b"-1", b"99999999999999999999", b"100000000", b"4097", b"1.5",
    b"true", b'"text"', b"''", b"[]", b"[1, 2]", b"[[1, 2], [3]]", b'["a", "b", "c"]', b"[true, false, true]",
    b"{}", b"{ a = 1 }", b"1979-05-27", b"07:32:00", b"1979-05-27T07:32:00Z", b"[nan, nan, nan]",
    b"[[1, 0, 0], [0, 1, 0], [0, 0, 1e308]]", b"[[1, 0, 0], [0, 1, 0], [0, 0, -1]]", b"0x10", b"1_000", b"",
]


def mutate_rig(data: bytes, ops: list[tuple[str, int, int, bytes]]) -> bytes:
    lines = data.split(b"\n")
    for name, a, b, tok in ops:
        n = len(lines)
        i, j = a % n, b % n
        if name == "value":  # replace the value of a `key = value` line
            k = lines[i].find(b"=")
            if k >= 0:
                lines[i] = lines[i][: k + 1] + b" " + tok
        elif name == "drop":
            del lines[i]
        elif name == "duplicate":
            lines.insert(i, lines[j])
        elif name == "swap":
            lines[i], lines[j] = lines[j], lines[i]
        elif name == "rename":  # a misspelt key or table
            lines[i] = lines[i].replace(b"_", b"", 1) if b % 2 else lines[i][::-1]
        elif name == "bom":
            lines[0] = b"\xef\xbb\xbf" + lines[0]
        elif name == "byte":
            ln = lines[i]
            k = b % (len(ln) + 1)
            lines[i] = ln[:k] + ODD_BYTES[b % len(ODD_BYTES)] + ln[k:]
        elif name == "truncate":
            joined = b"\n".join(lines)
            lines = joined[: b % (len(joined) + 1)].split(b"\n")
        lines = lines or [b""]
    return b"\n".join(lines)


rig_mutations = st.lists(
    st.tuples(st.sampled_from(["value", "value", "drop", "duplicate", "swap", "rename", "bom", "byte", "truncate"]),
              st.integers(0, 10_000), st.integers(0, 10_000), st.sampled_from(ODD_VALUES)),
    min_size=1, max_size=4,
)


@given(data=st.one_of(st.binary(max_size=600), rig_mutations.map(lambda ops: mutate_rig(RIG_TEXT, ops))))
def test_rig_toml_gives_a_rig_or_one_error(data):
    def load(path):
        return outcome(lambda: load_rig(path))

    rig = _with_file("rig.toml", data, load)
    if rig is not None:
        assert isinstance(rig, Rig)
        c = rig.camera
        assert 0 < c.width <= MAX_SENSOR_PX and 0 < c.height <= MAX_SENSOR_PX
        assert all(math.isfinite(v) for v in (c.fx, c.fy, c.cx, c.cy, *c.distortion))
        assert len(rig.landmarks) >= 1 and len(set(rig.landmark_ids.tolist())) == len(rig.landmarks)
        # what loads, saves and loads back the same
        back = _with_file("rig.toml", rig.to_toml().encode(), load_rig)
        assert back.camera == rig.camera and back.imu == rig.imu
        np.testing.assert_array_equal(back.landmark_positions, rig.landmark_positions)


@given(data=st.one_of(
    st.binary(max_size=200),
    st.tuples(st.just(b"199.09 198.41 132.19 110.57 -0.368 0.150 -0.0003 -0.0002 0.0\n"), mutations).map(
        lambda a: mutate_lines(a[0], a[1]))))
def test_calib_txt_gives_a_camera_or_one_error(data):
    cam = _with_file("calib.txt", data, lambda p: outcome(lambda: load_calib_txt(p)))
    if cam is not None:
        assert 0 < cam.width <= MAX_SENSOR_PX and cam.fx > 0 and cam.fy > 0
