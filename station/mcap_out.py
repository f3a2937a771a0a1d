"""``DIR/run.mcap`` for offline runs: NVBMs, LTKF tracks and estimates as JSON messages.

The offline runner has structured rows (``NVBM_DTYPE``, ``TRACK_DTYPE``, ``ESTIMATE_DTYPE``), not
wire messages: :class:`RunMcapWriter` extends the station's :class:`~station.recorder.McapRecorder`
(same channels machinery, ``json`` messages with ``jsonschema`` schemas) with :meth:`write_rows`,
one message per row, schema derived from the dtype. ``log_time`` = ``publish_time`` = the row's
camera-clock ``t`` in ns. Estimates also go to ``/<source>/pose`` as ``foxglove.PoseInFrame``.
"""

from __future__ import annotations

import numpy as np

from nvbm.messages.events import ESTIMATE_DTYPE, NVBM_DTYPE, TRACK_DTYPE

from .recorder import POSE_IN_FRAME_SCHEMA, McapRecorder, pose_in_frame

__all__ = ["RunMcapWriter", "dtype_json_schema", "NVBM_TOPIC", "TRACKS_TOPIC", "estimate_topic", "SCHEMA_TITLES"]

NVBM_TOPIC = "/nvbm"
TRACKS_TOPIC = "/tracks"
SCHEMA_TITLES = {NVBM_DTYPE: "nvbm.NvbmRow", TRACK_DTYPE: "nvbm.TrackRow", ESTIMATE_DTYPE: "nvbm.EstimateRow"}


def estimate_topic(source: str) -> str:
    return f"/estimate/{source}"


def dtype_json_schema(dtype: np.dtype, title: str) -> dict:
    """JSON schema of one row of a structured dtype (ints -> integer, floats -> number)."""
    props = {name: {"type": "integer" if dtype[name].kind in "iub" else "number"} for name in dtype.names}
    return {"title": title, "type": "object", "properties": props, "required": list(dtype.names)}


class RunMcapWriter(McapRecorder):
    """MCAP writer for structured result rows (use ``with``, or call :meth:`close`)."""

    def write_rows(self, topic: str, rows: np.ndarray) -> None:
        """Append ``rows`` (one of NVBM/TRACK/ESTIMATE dtypes), one JSON message per row."""
        if rows.shape[0] == 0:
            return
        title = SCHEMA_TITLES.get(rows.dtype)
        if title is None:
            raise ValueError(f"write_rows: dtype {rows.dtype} is not one of NVBM/TRACK/ESTIMATE_DTYPE")
        ch = self._channel(topic, title, lambda: dtype_json_schema(rows.dtype, title))  # built on first use only
        names = rows.dtype.names
        t_ns = np.rint(rows["t"] * 1e9).astype(np.int64).tolist()
        for stamp, rec in zip(t_ns, rows.tolist()):
            self._add(ch, stamp, stamp, dict(zip(names, rec)))

    def write_estimates(self, source: str, rows: np.ndarray) -> None:
        """Estimates on ``/estimate/<source>`` and their poses on ``/<source>/pose`` (Foxglove)."""
        self.write_rows(estimate_topic(source), rows)
        if rows.shape[0] == 0:
            return
        pc = self._channel(f"/{source}/pose", "foxglove.PoseInFrame", POSE_IN_FRAME_SCHEMA)
        p = np.stack([rows["px"], rows["py"], rows["pz"]], axis=-1)
        q = np.stack([rows["qx"], rows["qy"], rows["qz"], rows["qw"]], axis=-1)
        for t, pi, qi in zip(rows["t"].tolist(), p, q):
            stamp = int(round(t * 1e9))
            self._add(pc, stamp, stamp, pose_in_frame(t, pi, qi))
