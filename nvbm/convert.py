"""``nvbm convert IN OUT``: any readable recording written as an ECD folder, events.npz or HDF5.

The input is read through :func:`messages.formats.open_any` and streamed to the output one event
batch at a time (memory stays at one batch). IMU and ground truth are copied when the input has them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Literal

from nvbm.messages.errors import RecordingError
from nvbm.messages.formats import open_any
from nvbm.messages.recording import RIG_TOML, write_recording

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
    progress: Callable[[float, float], None] | None = None,
    batch_events: int = 1_000_000,
    overwrite: bool = False,
) -> Path:
    """Convert the recording ``inp`` (any format :func:`messages.formats.detect` knows) to ``out``.

    Args:
        inp: input recording (folder or file).
        out: for "ecd"/"npz" the output folder (gets rig.toml, events, imu.txt, groundtruth.txt);
            for "h5" the output file, with the rig saved as ``rig.toml`` beside it (an existing,
            different rig.toml there is an error).
        fmt: "ecd", "npz" or "h5". HDF5 stores times in integer microseconds (rounded).
        rig: rig.toml for the input (required unless one sits beside it).
        events_topic, imu_topic: passed to the reader (ROS topics, AEDAT4 stream ids, HDF5 groups).
        progress: called as ``progress(t_done_s, t_total_s)`` after each batch.
        overwrite: replace an existing output.

    Returns:
        ``out``.

    Raises:
        ValueError: unknown ``fmt``.
        RecordingError: unreadable input, or an output that exists (without ``overwrite``).
    """
    if fmt not in FORMATS_OUT:
        raise ValueError(f"fmt must be one of {', '.join(FORMATS_OUT)}, got {fmt!r}")
    inp, out = Path(inp), Path(out)
    rec = open_any(inp, rig, events_topic=events_topic, imu_topic=imu_topic)
    imu = rec.imu()
    gt = rec.groundtruth()
    t0, t1 = rec.duration_s() if progress is not None else (0.0, 0.0)
    total = max(t1 - t0, 1e-9)

    def batches():
        for b in rec.events(batch_events=batch_events):
            yield b
            if progress is not None and b.shape[0]:
                progress(float(b["t"][-1]) - t0, total)

    if fmt in ("ecd", "npz"):
        return write_recording(out, rec.rig, batches(), imu if imu.shape[0] else None, gt,
                               fmt="txt" if fmt == "ecd" else "npz", overwrite=overwrite)
    from nvbm.messages.formats.hdf5 import write_hdf5

    if out.exists() and not overwrite:
        raise RecordingError(f"{out}: already exists; expected a new file (or overwrite)")
    rig_path = out.parent / RIG_TOML
    text = rec.rig.to_toml()
    if rig_path.is_file() and rig_path.read_text() != text and not overwrite:
        raise RecordingError(f"{rig_path}: a different rig is already there; expected none (or overwrite)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        write_hdf5(tmp, batches(), imu if imu.shape[0] else None, gt)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    rec.rig.save(rig_path)
    return out
