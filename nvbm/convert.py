"""``nvbm convert IN OUT``: any readable recording written as an ECD folder, events.npz or HDF5.

The input is read through :func:`messages.formats.open_any` and streamed to the output one event
batch at a time (memory stays at one batch). IMU and ground truth are copied when the input has them.

The output never overlaps the input (it is not the input, does not hold it and does not lie inside
it; :func:`messages.outdir.check_disjoint`), and is written under a temporary name beside its final
one, renamed into place when complete: a folder by :class:`messages.outdir.StagedDir` (a non-empty
one replaced only with ``overwrite`` and only when nvbm wrote it), the HDF5 file by
:func:`messages.outdir.atomic_path`.
"""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path
from typing import Callable, Literal

from nvbm.messages.formats import open_any
from nvbm.messages.outdir import (OutputError, StagedDir, atomic_path, atomic_write, check_disjoint,
                                  check_parent_writable)
from nvbm.messages.formats.common import RIG_TOML
from nvbm.messages.recording import write_recording

__all__ = ["convert", "FORMATS_OUT"]

#: Output formats: "ecd" (folder, events.txt), "npz" (folder, events.npz), "h5" (one HDF5 file).
FORMATS_OUT = ("ecd", "npz", "h5")


def convert(
    inp: Path,
    out: Path,
    *,
    fmt: Literal["ecd", "npz", "h5"] = "ecd",
    rig: Path | None = None,
    events_topic: str | None = None,
    imu_topic: str | None = None,
    rover_imu_topic: str | None = None,
    progress: Callable[[float, float], None] | None = None,
    batch_events: int = 1_000_000,
    overwrite: bool = False,
) -> Path:
    """Convert the recording ``inp`` (any format :func:`messages.formats.detect` knows) to ``out``.

    Args:
        inp: input recording (folder or file).
        out: for "ecd"/"npz" the output folder (gets rig.toml, events, imu.txt, groundtruth.txt,
            and rover_imu.txt when the input has the rover's IMU);
            for "h5" the output file, with the rig saved as ``rig.toml`` beside it (an existing,
            different rig.toml there is an error).
        fmt: "ecd", "npz" or "h5". HDF5 stores times in integer microseconds (rounded).
        rig: rig.toml for the input (required unless one sits beside it).
        events_topic, imu_topic: passed to the reader (ROS topics, AEDAT4 stream ids, HDF5 groups).
        rover_imu_topic: the rover's own IMU topic of a ROS bag (or HDF5 group); carried as
            ``rover_imu.txt`` / ``rover_imu/``.
        progress: called as ``progress(t_done_s, t_total_s)`` after each batch.
        overwrite: replace an existing output (``nvbm convert --force``, alias ``--overwrite``): for
            a folder only an earlier nvbm output; for "h5" an HDF5 file and a different rig.toml
            beside it (never the input's own).

    Returns:
        ``out``.

    Raises:
        ValueError: unknown ``fmt``.
        RecordingError: unreadable input.
        OutputError: an output that overlaps the input, exists (without ``overwrite``), is a
            folder where the HDF5 file goes, or cannot be written.
    """
    if fmt not in FORMATS_OUT:
        raise ValueError(f"fmt must be one of {', '.join(FORMATS_OUT)}, got {fmt!r}")
    inp, out = Path(inp), Path(out)
    check_disjoint([inp, rig], [out])
    if fmt == "h5":
        _check_h5_target(out, overwrite)
        check_parent_writable(out)
        stage = None
    else:
        stage = StagedDir(out, kind="recording", force=overwrite)  # checked before the input is read
    with stage if stage is not None else nullcontext():
        rec = open_any(inp, rig, events_topic=events_topic, imu_topic=imu_topic, rover_imu_topic=rover_imu_topic)
        if fmt == "h5":
            return _write_h5(rec, inp, out, overwrite=overwrite, progress=progress, batch_events=batch_events)
        batches, imu, gt = _streams(rec, progress, batch_events)
        write_recording(stage.path, rec.rig, batches, imu, gt, fmt="txt" if fmt == "ecd" else "npz",
                        rover_imu=_rover_imu(rec))
        return stage.commit()


def _check_h5_target(out: Path, overwrite: bool) -> None:
    if out.is_dir():
        raise OutputError(f"{out}: is a folder; expected the path of the HDF5 file to write (a new path, or an HDF5 "
                          "file with --force)")
    if not out.exists():
        return
    if not overwrite:
        raise OutputError(f"{out}: already exists; expected a new file (or --force to replace it)")
    with open(out, "rb") as fh:
        if fh.read(8) != b"\x89HDF\r\n\x1a\n":
            raise OutputError(f"{out}: is not an HDF5 file; --force replaces only an HDF5 file (expected a new path)")


def _streams(rec, progress, batch_events):
    """The input's event batches (calling ``progress``), IMU (None when it has none) and ground truth."""
    imu = rec.imu()
    gt = rec.groundtruth()
    t0, t1 = rec.duration_s() if progress is not None else (0.0, 0.0)
    total = max(t1 - t0, 1e-9)

    def batches():
        for b in rec.events(batch_events=batch_events):
            yield b
            if progress is not None and b.shape[0]:
                progress(float(b["t"][-1]) - t0, total)

    return batches(), imu if imu.shape[0] else None, gt


def _rover_imu(rec):
    """The input's rover IMU (None when it has none; a reader without the method has none)."""
    read = getattr(rec, "rover_imu", None)
    return None if read is None else read()


def _write_h5(rec, inp: Path, out: Path, *, overwrite: bool, progress, batch_events: int) -> Path:
    """``out`` (HDF5) and the rig as ``rig.toml`` beside it."""
    from nvbm.messages.formats.hdf5 import write_hdf5

    rig_path = out.parent / RIG_TOML
    text = rec.rig.to_toml()
    if rig_path.is_file() and rig_path.read_text() != text:
        source = Path(rec.rig.source)
        if source.is_file() and source.resolve() == rig_path.resolve():
            raise OutputError(f"{rig_path}: is the input's rig; writing the different rig of {out.name} there would "
                              f"change the input {inp}; expected {out.name} in another folder")
        if not overwrite:
            raise OutputError(f"{rig_path}: a different rig is already there; expected none (or --force to "
                              "replace it)")
    batches, imu, gt = _streams(rec, progress, batch_events)
    with atomic_path(out) as tmp:
        write_hdf5(tmp, batches, imu, gt, rover_imu=_rover_imu(rec))
    with atomic_write(rig_path) as fh:
        fh.write(text)
    return out
