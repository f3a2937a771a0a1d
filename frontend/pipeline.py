"""``FrontEnd``: events and IMU in, NVBMs and LTKF tracks out (paper §III, §IV-A).

A pure object: no I/O, no clocks. Feed it, in time order (camera clock), event batches with
:meth:`FrontEnd.process_events` and IMU samples with :meth:`FrontEnd.process_imu` (IMU clock, as
recorded: the rig's ``time_offset_s`` is applied here). Each call returns what became final:

- NVBMs (``NVBM_DTYPE``), one per identified landmark per closed window of ``window_s`` (10 ms,
  = tau, so NVBMs come at 100 Hz); ``t`` is the window's end, ``u_px, v_px`` raw sensor pixels;
- tracks (``TRACK_DTYPE``), every live LTKF track at each IMU sample, undistorted pixels.

A window ``[t0, t0 + window_s)`` is closed once the stream has passed its end: by an event at or
after it, or by an IMU sample at or after it (the caller delivers events and IMU merged in time
order, so nothing earlier can still arrive).

Time of a centroid. A window's centroid averages the spot over the window, i.e. it locates the
landmark near the mean time of its transitions, not at the window's end. With motion compensation
on (default) the centroid is moved to the window's end with the LTKF's predicted pixel velocity:
``c(t_end) = c + c_dot (t_end - mean t_k)``, so that ``t`` and ``(u, v)`` of an NVBM agree.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Callable, ContextManager, NamedTuple

import numpy as np

from messages.camera import distort_pixels, undistort_pixels
from messages.events import NVBM_DTYPE, TRACK_DTYPE
from messages.feedback import BackendFeedback
from messages.rig import DEFAULT_FD_HZ, Rig

from .centroids import blob_centroid
from .clustering import LandmarkIdentifier
from .ltkf import Ltkf, LtkfConfig
from .transitions import TRANSITION_DTYPE, TransitionDetector


@dataclass(frozen=True)
class FrontEndConfig:
    tau_s: float = 1.0 / DEFAULT_FD_HZ  # max period considered (paper: 10 ms, f_d = 100 Hz)
    window_s: float = 0.01  # NVBM window (100 Hz)
    j_max: int = 10  # GMM components swept by BIC
    motion_compensation: bool = True
    ltkf: LtkfConfig = field(default_factory=LtkfConfig)

    def __post_init__(self) -> None:
        if not (0 < self.window_s <= 1.0):
            raise ValueError(f"FrontEndConfig.window_s must be in (0, 1] s, got {self.window_s}")
        if not (0 < self.tau_s <= 1.0):
            raise ValueError(f"FrontEndConfig.tau_s must be in (0, 1] s, got {self.tau_s}")
        if not (1 <= self.j_max <= 20):
            raise ValueError(f"FrontEndConfig.j_max must be in 1..20, got {self.j_max}")


class FrontEndOutput(NamedTuple):
    nvbms: np.ndarray  # NVBM_DTYPE
    tracks: np.ndarray  # TRACK_DTYPE


Profiler = Callable[[str], ContextManager]


def _no_profile(_name: str) -> ContextManager:
    return nullcontext()


class FrontEnd:
    """Events + IMU -> NVBMs + LTKF tracks; see the module docstring for the contract."""

    def __init__(self, rig: Rig, config: FrontEndConfig | None = None, *, profiler: Profiler | None = None):
        self.rig = rig
        self.config = config or FrontEndConfig()
        self._profile = profiler or _no_profile
        cam = rig.camera
        self.detector = TransitionDetector(cam.width, cam.height, tau_s=self.config.tau_s)
        self.identifier = LandmarkIdentifier(
            rig.frequencies_hz, rig.landmark_ids, fd_hz=1.0 / self.config.tau_s, j_max=self.config.j_max
        )
        self.ltkf = Ltkf(cam, self.config.ltkf)
        self._R_CB = rig.camera_imu.R_CB
        self._t_CB = rig.camera_imu.t_CB
        self._t_BC = -self._R_CB.T @ self._t_CB  # camera centre in B
        self._positions = {lm.id: lm.position for lm in rig.landmarks}
        self._pending: list[np.ndarray] = []
        self._window_start: float | None = None
        self._feedback: BackendFeedback | None = None
        self._last_gyro_B = np.zeros(3)
        self.last_fit = None  # the last window's GMM fit (for plots)
        self.stats = {"windows": 0, "windows_with_nvbm": 0, "nvbms": 0, "transitions": 0, "events": 0,
                      "imu": 0, "gyro_only_imu": 0}

    # ------------------------------------------------------------------ inputs

    def set_estimate(self, feedback: BackendFeedback | None) -> None:
        """Hand the back end's latest estimate to the LTKF (``None`` forgets it)."""
        self._feedback = feedback

    def process_events(self, events: np.ndarray) -> FrontEndOutput:
        """Feed a time-ordered ``EVENT_DTYPE`` batch (camera clock)."""
        if events.shape[0] == 0:
            return FrontEndOutput(np.empty(0, NVBM_DTYPE), np.empty(0, TRACK_DTYPE))
        self.stats["events"] += int(events.shape[0])
        if self._window_start is None:
            w = self.config.window_s
            self._window_start = float(np.floor(events["t"][0] / w) * w)
        with self._profile("transitions"):
            tr = self.detector(events)
        if tr.shape[0]:
            self._pending.append(tr)
            self.stats["transitions"] += int(tr.shape[0])
        nv = self._close_windows(float(events["t"][-1]))
        return FrontEndOutput(nv, np.empty(0, TRACK_DTYPE))

    def process_imu(self, imu: np.ndarray) -> FrontEndOutput:
        """Feed ``IMU_DTYPE`` samples (IMU clock); returns NVBMs closed by them and one track set per sample."""
        nvbms, tracks = [], []
        offset = self.rig.camera_imu.time_offset_s
        for s in np.atleast_1d(imu):
            t_cam = float(s["t"]) + offset
            nvbms.append(self._close_windows(t_cam))
            gyro_B = np.array([s["gx"], s["gy"], s["gz"]], dtype=np.float64)
            with self._profile("ltkf_predict"):
                self.ltkf.predict_to(t_cam)  # zero-order hold of the previous control
                self._set_control(t_cam, gyro_B)
                self.ltkf.prune()
            self.stats["imu"] += 1
            if self.ltkf.mode != "full":
                self.stats["gyro_only_imu"] += 1
            tracks.append(self._track_rows(t_cam))
        return FrontEndOutput(_cat(nvbms, NVBM_DTYPE), _cat(tracks, TRACK_DTYPE))

    def flush(self, t_end_s: float | None = None) -> FrontEndOutput:
        """Close the windows that end by ``t_end_s`` (default: all complete ones seen so far)."""
        t = t_end_s if t_end_s is not None else (self.ltkf.t_s or -np.inf)
        return FrontEndOutput(self._close_windows(t), np.empty(0, TRACK_DTYPE))

    # ------------------------------------------------------------------ internals

    @property
    def status(self) -> dict:
        return {"ltkf_mode": self.ltkf.mode, "tracks": sorted(self.ltkf.tracks), **self.stats}

    def _set_control(self, t_cam: float, gyro_B: np.ndarray) -> None:
        fb = self._feedback
        fresh = fb is not None and abs(t_cam - fb.t_s) <= self.config.ltkf.stale_s
        if fb is not None and fb.gyro_bias_B is not None and fresh:
            gyro_B = gyro_B - fb.gyro_bias_B
        self._last_gyro_B = gyro_B
        w_C = self._R_CB @ gyro_B
        if not fresh:
            self.ltkf.set_control(w_C)
            return
        # camera centre velocity in L: v_B + R_LB (w_B x t_BC); expressed in C
        v_cam_L = fb.v_L + fb.R_LB @ np.cross(gyro_B, self._t_BC)
        R_CL = self._R_CB @ fb.R_LB.T
        v_C = R_CL @ v_cam_L
        p_cam_L = fb.p_LB + fb.R_LB @ self._t_BC
        depths = {i: float(R_CL[2] @ (X - p_cam_L)) for i, X in self._positions.items()}
        self.ltkf.set_control(w_C, v_C, depths)

    def _track_rows(self, t_cam: float) -> np.ndarray:
        tracks = self.ltkf.tracks
        out = np.empty(len(tracks), TRACK_DTYPE)
        for k, (i, tr) in enumerate(sorted(tracks.items())):
            out[k] = (t_cam, i, tr.x[0], tr.x[1], 0.5 * (tr.P[0, 0] + tr.P[1, 1]))
        return out

    def _close_windows(self, t_now: float) -> np.ndarray:
        if self._window_start is None:
            return np.empty(0, NVBM_DTYPE)
        w = self.config.window_s
        rows = []
        # tolerate float rounding of window edges (1 ns)
        while self._window_start + w <= t_now + 1e-9:
            t0, t1 = self._window_start, self._window_start + w
            self._window_start = t1
            rows.append(self._process_window(t0, t1))
        return _cat(rows, NVBM_DTYPE)

    def _take(self, t1: float) -> np.ndarray:
        if not self._pending:
            return np.empty(0, TRANSITION_DTYPE)
        buf = self._pending[0] if len(self._pending) == 1 else np.concatenate(self._pending)
        k = int(np.searchsorted(buf["t"], t1, side="left"))
        head, tail = buf[:k], buf[k:]
        self._pending = [tail] if tail.shape[0] else []
        return head

    def _process_window(self, t0: float, t1: float) -> np.ndarray:
        self.stats["windows"] += 1
        tr = self._take(t1)
        if tr.shape[0] == 0:
            return np.empty(0, NVBM_DTYPE)
        with self._profile("clustering"):
            ids = self.identifier(tr)
        self.last_fit = getattr(self.identifier, "last_fit", None)
        if not ids:
            return np.empty(0, NVBM_DTYPE)
        cam = self.rig.camera
        out = []
        for ident in ids:
            members = tr[ident.member]
            with self._profile("centroids"):
                c = blob_centroid(members["x"], members["y"], cam.width, cam.height)
            if c is None:
                continue
            u, v, _n = c
            uv_raw = np.array([[u, v]])
            uv_und = undistort_pixels(cam, uv_raw)[0]
            if self.config.motion_compensation and ident.landmark_id in self.ltkf.tracks:
                dt = t1 - float(members["t"].mean())
                uv_und = uv_und + self.ltkf.pixel_velocity(ident.landmark_id) * dt
                uv_raw = distort_pixels(cam, uv_und[None])
            with self._profile("ltkf_update"):
                self.ltkf.update(ident.landmark_id, uv_und, t1)
            out.append((t1, self.config.window_s, ident.landmark_id, ident.freq_hz,
                        float(uv_raw[0, 0]), float(uv_raw[0, 1]), int(members.shape[0])))
        if out:
            self.stats["windows_with_nvbm"] += 1
            self.stats["nvbms"] += len(out)
        return np.array(out, dtype=NVBM_DTYPE)


def _cat(parts: list[np.ndarray], dtype: np.dtype) -> np.ndarray:
    parts = [p for p in parts if p.shape[0]]
    if not parts:
        return np.empty(0, dtype)
    return parts[0] if len(parts) == 1 else np.concatenate(parts)
