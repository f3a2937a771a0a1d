"""Run a scenario: trajectory, IMU, ground truth, true projections and the streamed event chunks.

:func:`simulate` computes everything but the events up front (small: a 10-minute run is 120 k IMU
and ground-truth samples and 600 k x N projections) and returns a :class:`SimResult` whose
:meth:`SimResult.chunks` generates the events lazily, chunk by chunk (0.25 s), from the seed --
each call regenerates the identical stream. :func:`run_sim` writes a recording folder:

```
DIR/events.txt|npz, imu.txt, groundtruth.txt, rig.toml   (messages.recording.write_recording)
DIR/rig_true.toml           the rig the simulation ran on, written when it differs from rig.toml
                            (a tilted rover: its gravity_direction_L) and always with calibration
                            errors (the true values with rig.toml's [uncertainty] and landmark sigmas)
DIR/truth_projections.npz   t (T,) camera clock s; landmark_ids (N,); u, v (T, N) raw (distorted)
                            pixels, NaN when behind/outside the visible cone; u_ideal, v_ideal
                            (T, N) undistorted pixels; depth_m (T, N) z in C; visible (T, N) bool
                            (in front, centre inside the sensor, not occluded)
DIR/rover_imu.txt           a driving rover's own IMU (rover IMU clock, frame R; rig [rover_imu])
DIR/rover_groundtruth.txt   a driving rover's T_WL (L in the world W, TUM, camera clock, 200 Hz)
DIR/scenario.json           name, seed, duration, description, physics switches, trajectory spec,
                            occlusions, gravity (rover tilt, true and written directions in L),
                            true LED frequencies/phases, IMU initial biases, sensor
                            nuisances (hot pixels, lamp, mains), event counts per source,
                            calibration_errors (rig.toml minus rig_true.toml, or null); a
                            driving rover's drive spec and rover IMU initial biases ("rover");
                            with a textured ground ("texture"): target_mevs, achieved_mevs (its
                            events / duration), pilot_mevs (the calibration's estimate), contrast,
                            total_mevs and the texture's fraction of the events
```

Clocks: events, ground truth and projections are on the camera clock; ``imu`` is on the IMU
clock (``t_camera = t_imu + time_offset_s``). Ground truth is ``T_LB`` at 200 Hz. A driving rover
(``Scenario.rover``, :mod:`sim.rover`): both vehicles move in the world, ``T_LB = T_WL^-1 T_WB``,
the UAV's IMU measures the UAV's world motion and the rover's IMU (its own clock,
``t_camera = t_rover + [rover_imu].time_offset_s``) the rover's.

A textured ground (``Physics.texture_rate_mevs`` > 0, :mod:`sim.texture`): :func:`simulate`
calibrates its contrast on a pilot sample of the run (random pixels in windows spread over the
duration) so the mean texture rate meets the target; its events stream with the others, in
chunks shortened to ~1.5 M texture events each.

The folder is written under a temporary name beside ``DIR`` and renamed into place when complete
(:class:`messages.outdir.StagedDir`), so an interrupted or failed simulation leaves no partial
recording for ``nvbm run`` to accept; a non-empty ``DIR`` is replaced only with ``overwrite`` and
only when nvbm wrote it.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from nvbm.messages.outputs import json_default

from .errors import SimError
from .eventcam import (
    SRC_HOT,
    SRC_LAMP,
    SRC_NOISE,
    SRC_TEXTURE,
    EventChunk,
    EventStream,
    LedSet,
    SensorMaps,
    camera_points,
    in_sensor,
    make_leds,
    make_sensor_maps,
    project,
)
from .imu import simulate_imu
from .rover import RelativeTrajectory, RoverPath, build_follow, build_rover, simulate_rover_imu
from .scenarios import Scenario, get_scenario, list_scenarios
from .texture import GroundTexture, calibrate, make_texture
from .trajectory import Trajectory, build_trajectory

Progress = Callable[[float], None]

#: The truth beside ``rig.toml`` when the two differ.
RIG_TRUE_TOML = "rig_true.toml"
#: A driving rover's true ``T_WL`` (TUM, camera clock).
ROVER_GROUNDTRUTH_TXT = "rover_groundtruth.txt"


@dataclass(frozen=True)
class TruthProjections:
    """True landmark projections over time (camera clock); arrays (T, N) float32 unless stated."""

    t: np.ndarray  # (T,) seconds
    landmark_ids: np.ndarray  # (N,)
    u: np.ndarray  # raw (distorted) pixel column, NaN outside the visible cone
    v: np.ndarray  # raw pixel row
    u_ideal: np.ndarray  # undistorted (pinhole K) pixel column
    v_ideal: np.ndarray
    depth_m: np.ndarray  # z of the landmark in C, metres
    visible: np.ndarray  # bool: in front, centre inside the sensor, not occluded

    def at(self, t: np.ndarray, landmark_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Raw pixel (u, v) of one landmark linearly interpolated at times t."""
        j = int(np.flatnonzero(self.landmark_ids == landmark_id)[0])
        return np.interp(t, self.t, self.u[:, j]), np.interp(t, self.t, self.v[:, j])

    def save(self, path: str | Path) -> None:
        np.savez_compressed(
            path,
            t=self.t,
            landmark_ids=self.landmark_ids,
            u=self.u,
            v=self.v,
            u_ideal=self.u_ideal,
            v_ideal=self.v_ideal,
            depth_m=self.depth_m,
            visible=self.visible,
        )


@dataclass
class SimResult:
    """Everything one simulation produces. Events come lazily from :meth:`chunks`."""

    scenario: Scenario
    seed: int
    duration_s: float
    trajectory: Trajectory
    imu: np.ndarray  # IMU_DTYPE, IMU clock
    imu_bias: np.ndarray  # (N, 6) true accel (m/s^2) then gyro (rad/s) bias per IMU sample
    groundtruth: np.ndarray  # POSE_DTYPE T_LB at groundtruth_rate_hz, camera clock
    truth: TruthProjections
    leds: LedSet
    maps: SensorMaps
    stream: EventStream = field(repr=False)
    progress: Progress | None = field(default=None, repr=False)
    rover: RoverPath | None = None  # a driving rover's T_WL(t); None: parked
    rover_imu: np.ndarray | None = None  # ROVER_IMU_DTYPE, rover IMU clock
    rover_imu_bias: np.ndarray | None = None  # (N, 6) its true accel then gyro bias
    rover_groundtruth: np.ndarray | None = None  # POSE_DTYPE T_WL at groundtruth_rate_hz, camera clock
    texture: GroundTexture | None = None  # the calibrated ground texture (Physics.texture_rate_mevs > 0)

    @property
    def rig(self):
        """The true rig: what the simulation ran on (``Scenario.true_rig``)."""
        return self.scenario.true_rig

    @property
    def written_rig(self):
        """The rig the recording's ``rig.toml`` says (``Scenario.rig``), before any calibration errors."""
        return self.scenario.rig

    def chunks(self) -> Iterator[EventChunk]:
        """Time-ordered event chunks with per-event sources; calls ``progress(fraction)`` after each."""
        for ch in self.stream.chunks(self.duration_s, self.scenario.chunk_s):
            yield ch
            if self.progress is not None:
                self.progress(min(ch.t1 / self.duration_s, 1.0))

    def events(self) -> Iterator[np.ndarray]:
        """Time-ordered ``EVENT_DTYPE`` chunks (what ``write_recording`` takes)."""
        for ch in self.chunks():
            yield ch.events

    def all_events(self) -> tuple[np.ndarray, np.ndarray]:
        """The whole stream at once, (events, source): for short runs and tests."""
        evs, srcs = [], []
        for ch in self.chunks():
            evs.append(ch.events)
            srcs.append(ch.source)
        return np.concatenate(evs), np.concatenate(srcs)


def _truth(scn: Scenario, traj: Trajectory, stream: EventStream, duration_s: float) -> TruthProjections:
    rig = scn.true_rig
    n = int(math.floor(duration_s * scn.truth_rate_hz + 1e-9)) + 1
    t = np.arange(n) / scn.truth_rate_hz
    P = rig.landmark_positions
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("u", "v", "u0", "v0", "z", "vis")}
    for s in range(0, n, 20000):  # bounded memory on long runs
        ts = t[s : s + 20000]
        p_C = camera_points(traj, rig, ts, P)  # (T, N, 3)
        u, v, u0, v0, front = project(rig, p_C)
        hidden = np.stack([stream.occluded(np.full(len(ts), j), ts) for j in range(len(P))], axis=1)
        # float32: ~6e-5 px resolution at 640 px, half the memory of a long run
        for k, a in (("u", u), ("v", v), ("u0", u0), ("v0", v0), ("z", p_C[..., 2])):
            cols[k].append(a.astype(np.float32))
        cols["vis"].append(front & in_sensor(rig, u, v) & ~hidden)
    c = {k: np.concatenate(a) for k, a in cols.items()}
    return TruthProjections(t, rig.landmark_ids, c["u"], c["v"], c["u0"], c["v0"], c["z"], c["vis"])


#: The shortest recording worth writing: one NVBM window of the front end (10 ms).
MIN_WINDOW_S = 0.01


def min_duration_s(scenario: Scenario) -> float:
    """The shortest duration (camera seconds) with one 10 ms NVBM window, two IMU samples and two
    ground-truth poses: anything shorter gives a recording the pipeline can make nothing of."""
    rig = scenario.true_rig
    rate, off = rig.imu.rate_hz, rig.camera_imu.time_offset_s
    k0 = max(int(np.ceil(-off * rate - 1e-9)), 0)  # the first IMU sample at camera time >= 0 (imu_times)
    second_imu = (k0 + 1) / rate + off
    return float(max(MIN_WINDOW_S, second_imu, 1.0 / scenario.groundtruth_rate_hz))


#: The largest texture rate accepted, Mev/s (a DVXplorer reads out at most ~165 Mev/s; the simulator's
#: chunks and tests are sized for the 0.5-20 Mev/s of real dense scenes).
MAX_TEXTURE_MEVS = 100.0


def check_texture_rate(rate) -> float:
    """``rate`` as a texture rate in Mev/s, or a ``SimError`` saying what was expected."""
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or not (
            0.0 <= rate <= MAX_TEXTURE_MEVS):
        raise SimError(f"texture rate (--texture-rate, Physics.texture_rate_mevs) {rate!r}: expected Mev/s in "
                       f"[0, {MAX_TEXTURE_MEVS:g}] (0 = no texture)")
    return float(rate)


def _check_run_args(scenario: Scenario, seed: int, duration_s: float | None) -> float:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SimError(f"seed: expected an integer >= 0, got {seed!r}")
    d = scenario.duration_s if duration_s is None else duration_s
    if isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d) or d <= 0:
        raise SimError(f"duration_s: expected a finite number of seconds > 0, got {d!r}")
    check_texture_rate(scenario.physics.texture_rate_mevs)
    d_min = min_duration_s(scenario)
    if d < d_min - 1e-12:
        raise SimError(f"duration {d!r} s is too short for scenario {scenario.name!r}; expected at least "
                       f"{d_min:.4g} s (one {MIN_WINDOW_S * 1e3:.0f} ms NVBM window, two IMU samples at "
                       f"{scenario.rig.imu.rate_hz:g} Hz)")
    return float(d)


def simulate(
    scenario: Scenario | str,
    *,
    seed: int = 0,
    duration_s: float | None = None,
    progress: Progress | None = None,
) -> SimResult:
    """Simulate a scenario (a :class:`Scenario` or a built-in name).

    Args:
        seed: every random draw derives from it (same seed, same everything).
        duration_s: seconds of camera time, default the scenario's.
        progress: called with the fraction done (0..1] after each event chunk is generated.
    """
    scn = get_scenario(scenario) if isinstance(scenario, str) else scenario
    duration = _check_run_args(scn, seed, duration_s)
    seed = int(seed)
    rig = scn.true_rig  # everything physical runs on the truth
    moving: dict = {}
    if scn.rover is None:
        traj = build_trajectory(scn.trajectory, scn.physics, rig.imu.gravity_L, duration, seed)
    else:
        traj, moving = _driving(scn, duration, seed)
    imu, bias = simulate_imu(traj, rig, scn.physics, duration, seed)
    n_gt = int(math.floor(duration * scn.groundtruth_rate_hz + 1e-9)) + 1
    gt = traj.poses(np.arange(n_gt) / scn.groundtruth_rate_hz)
    if moving:
        moving["rover_groundtruth"] = moving["rover"].poses(gt["t"])
    leds = make_leds(rig, scn.physics, scn.led_intensity_mcd, seed)
    maps = make_sensor_maps(rig, scn.physics, seed)
    texture = None
    if scn.physics.texture_rate_mevs > 0:
        texture = calibrate(make_texture(rig, seed), traj, maps.threshold, maps.width, maps.height, duration,
                            scn.physics.texture_rate_mevs, seed)
    stream = EventStream(traj, rig, scn.physics, leds, maps, scn.occlusions, seed, texture=texture)
    truth = _truth(scn, traj, stream, duration)
    return SimResult(scn, seed, duration, traj, imu, bias, gt, truth, leds, maps, stream, progress, **moving,
                     texture=texture)


def _driving(scn: Scenario, duration: float, seed: int) -> tuple[RelativeTrajectory, dict]:
    """A driving rover's world trajectories (:mod:`sim.rover`), ``T_LB`` from them, and its IMU."""
    rig = scn.true_rig
    if rig.rover_imu is None:
        raise SimError(f"scenario {scn.name!r}: a driving rover needs the rig's [rover_imu] (its IMU's mount and noise)")
    if not rig.imu.level:
        raise SimError(f"scenario {scn.name!r}: a driving rover's tilt comes from its ground; expected "
                       f"Physics.rover_tilt_deg = (0, 0), got {scn.physics.rover_tilt_deg}")
    spec = scn.trajectory
    rover = build_rover(scn.rover, seed)
    uav = build_follow(rover, scn.physics, rig.imu.gravity, seed, wander_m=spec.wander_m, wander_hz=spec.wander_hz,
                       yaw_wander_deg=spec.yaw_wander_deg)
    r_imu, r_bias = simulate_rover_imu(rover, rig.rover_imu, scn.physics, rig.imu.gravity, duration, seed)
    return RelativeTrajectory(uav, rover, float(duration)), {"rover": rover, "rover_imu": r_imu,
                                                              "rover_imu_bias": r_bias}


def run_sim(
    scenario: str | Scenario,
    out: str | Path,
    *,
    seed: int = 0,
    duration_s: float | None = None,
    fmt: str = "txt",
    progress: bool | Progress = True,
    overwrite: bool = False,
    miscalibrate: bool = False,
    calibration_seed: int | None = None,
    calibration_scale: float | None = None,
    texture_rate_mevs: float | None = None,
) -> Path:
    """Simulate and write a recording folder (see the module docstring); returns its path.

    Args:
        fmt: events as "txt" (``events.txt``) or "npz" (``events.npz``).
        progress: True shows a tqdm bar on stderr, a callable gets the fraction done, False none.
        overwrite: replace an earlier nvbm output in ``out`` (``nvbm sim --force``); without it a
            non-empty ``out`` is an :class:`~messages.outdir.OutputError`, as is one nvbm did not write.
        miscalibrate: write ``rig.toml`` with seeded calibration errors drawn from the declared
            uncertainty (:func:`sim.calibration_errors.miscalibrate`; its gravity direction stays
            the scenario rig's) and the truth as ``rig_true.toml``; the errors go into
            ``scenario.json``'s ``calibration_errors``. The simulation runs on the truth either way.
        calibration_seed: the errors' seed (default ``seed``).
        calibration_scale: multiplies every drawn error (default 1; 0: the exact values, table declared).
        texture_rate_mevs: the textured ground's target event rate, Mev/s (``Physics.texture_rate_mevs``;
            0: none); None keeps the scenario's. ``scenario.json``'s ``texture`` gives the rate achieved.
    """
    if fmt not in ("txt", "npz"):
        raise SimError(f"fmt: expected 'txt' or 'npz', got {fmt!r}")
    from nvbm.messages.outdir import StagedDir

    scn = get_scenario(scenario) if isinstance(scenario, str) else scenario
    if texture_rate_mevs is not None:
        scn = scn.with_physics(texture_rate_mevs=check_texture_rate(texture_rate_mevs))
    _check_run_args(scn, seed, duration_s)  # before any folder is made
    rigs = written_rigs(scn, seed=seed, miscalibrate=miscalibrate, calibration_seed=calibration_seed,
                        calibration_scale=calibration_scale)  # bad errors too
    with StagedDir(out, kind="recording", force=overwrite) as stage:
        _write_sim(scn, stage.path, seed=seed, duration_s=duration_s, fmt=fmt, progress=progress, rigs=rigs)
        return stage.commit()


def written_rigs(scenario: Scenario, *, seed: int = 0, miscalibrate: bool = False, calibration_seed: int | None = None,
                 calibration_scale: float | None = None) -> tuple:
    """``(rig.toml's rig, rig_true.toml's rig, calibration errors or None)`` of a recording.

    Without ``miscalibrate``: the scenario's rig and the truth it runs on (the same unless the
    rover is tilted). With it: the drawn rig (gravity direction as the scenario's rig says), the
    truth declaring the same ``[uncertainty]`` and landmark sigmas, and the errors (written minus
    true, :func:`sim.calibration_errors.calibration_errors`).
    """
    from .calibration_errors import calibration_errors, declared_truth
    from .calibration_errors import miscalibrate as draw

    truth = scenario.true_rig
    if not miscalibrate:
        if calibration_seed is not None or calibration_scale is not None:
            raise SimError("calibration_seed and calibration_scale apply only with miscalibrate=True")
        return scenario.rig, truth, None
    c_seed = seed if calibration_seed is None else calibration_seed
    scale = 1.0 if calibration_scale is None else calibration_scale
    written, _ = draw(truth, c_seed, scale=scale)
    written = replace(written, imu=replace(written.imu, gravity_direction_L=scenario.rig.imu.gravity_direction_L))
    truth = declared_truth(truth)
    return written, truth, calibration_errors(written, truth, seed=int(c_seed), scale=float(scale))


def _write_sim(scenario: Scenario, out: Path, *, seed: int, duration_s: float | None, fmt: str,
               progress: bool | Progress, rigs: tuple) -> Path:
    """:func:`run_sim`'s work, into the (temporary) folder ``out``."""
    from nvbm.messages.outdir import atomic_write
    from nvbm.messages.recording import write_recording  # the contract layer's writer

    bar = None
    if progress is True:
        from tqdm import tqdm

        scn_name = scenario if isinstance(scenario, str) else scenario.name
        bar = tqdm(total=100, desc=f"sim {scn_name}", unit="%", leave=False)
        last = [0]

        def cb(frac: float) -> None:
            pct = int(round(frac * 100))
            bar.update(pct - last[0])
            last[0] = pct

    elif callable(progress):
        cb = progress
    else:
        cb = None
    res = simulate(scenario, seed=seed, duration_s=duration_s, progress=cb)
    written, truth, cal_errors = rigs
    counts: dict[str, int] = {}
    ids = res.rig.landmark_ids

    def counted() -> Iterator[np.ndarray]:
        for ch in res.chunks():
            src = ch.source
            counts["noise"] = counts.get("noise", 0) + int(np.count_nonzero(src == SRC_NOISE))
            counts["hot"] = counts.get("hot", 0) + int(np.count_nonzero(src == SRC_HOT))
            counts["lamp"] = counts.get("lamp", 0) + int(np.count_nonzero(src == SRC_LAMP))
            if res.texture is not None:
                counts["texture"] = counts.get("texture", 0) + int(np.count_nonzero(src == SRC_TEXTURE))
            for lid in ids:
                key = f"led_{lid}"
                counts[key] = counts.get(key, 0) + int(np.count_nonzero(src == lid))
            yield ch.events

    try:
        path = Path(write_recording(out, written, counted(), res.imu, res.groundtruth, fmt=fmt,
                                    rover_imu=res.rover_imu))
    finally:
        if bar is not None:
            bar.close()
    res.truth.save(path / "truth_projections.npz")
    if res.rover_groundtruth is not None:
        from nvbm.messages.formats.ecd import write_groundtruth_txt

        write_groundtruth_txt(path / ROVER_GROUNDTRUTH_TXT, res.rover_groundtruth)
    true_toml = truth.to_toml()
    if cal_errors is not None or true_toml != written.to_toml():  # a miscalibrated recording always has it
        with atomic_write(path / RIG_TRUE_TOML) as fh:
            fh.write(true_toml)
    total = sum(counts.values())
    scn = res.scenario
    meta = {
        "name": scn.name,
        "description": scn.description,
        "seed": res.seed,
        "duration_s": res.duration_s,
        "format": fmt,
        "clocks": "events, groundtruth, truth_projections: camera clock; imu: IMU clock "
        "(t_camera = t_imu + time_offset_s)",
        "physics": scn.physics.switches(),
        "trajectory": asdict(scn.trajectory),
        "occlusions": [list(o) for o in scn.occlusions],
        "led_intensity_mcd": scn.led_intensity_mcd,
        "leds": {
            "ids": res.leds.ids,
            "nominal_hz": res.rig.frequencies_hz,
            "true_hz": res.leds.freq_hz,
            "phase_cycles": res.leds.phase,
        },
        "gravity": {
            "rover_tilt_deg": list(scn.physics.rover_tilt_deg),
            "true_direction_L": list(res.rig.imu.gravity_direction_L),
            "written_direction_L": list(written.imu.gravity_direction_L),
            "true_tilt_deg": res.rig.imu.tilt_deg,
        },
        "imu_initial_bias": {"accel_mps2": res.imu_bias[0, :3], "gyro_rad_s": res.imu_bias[0, 3:]},
        "sensor": {
            "hot_pixels_xy": np.stack([res.maps.hot_pix % res.maps.width, res.maps.hot_pix // res.maps.width], 1),
            "hot_rate_hz": res.maps.hot_rate_hz,
            "lamp_pixels": int(len(res.maps.lamp_pix)),
            "mains_hz": res.maps.mains_hz,
        },
        "events": {"total": total, "rate_hz": total / res.duration_s, "by_source": counts},
        "calibration_errors": cal_errors,
    }
    if res.texture is not None:
        tex = res.texture
        meta["texture"] = {
            "target_mevs": tex.target_mevs,
            "achieved_mevs": counts.get("texture", 0) / res.duration_s / 1e6,
            "pilot_mevs": tex.pilot_mevs,
            "contrast": tex.contrast,
            "total_mevs": total / res.duration_s / 1e6,
            "fraction_of_events": counts.get("texture", 0) / total if total else 0.0,
        }
    if res.rover is not None:  # (a parked rover's scenario.json is as before)
        meta["rover"] = {
            "drive": asdict(scn.rover),
            "rover_imu_initial_bias": {"accel_mps2": res.rover_imu_bias[0, :3], "gyro_rad_s": res.rover_imu_bias[0, 3:]},
            "clocks": "rover_imu: rover IMU clock (t_camera = t_rover + [rover_imu].time_offset_s); "
                      "rover_groundtruth (T_WL): camera clock",
        }
    with atomic_write(path / "scenario.json") as fh:
        fh.write(json.dumps(meta, indent=2, default=json_default) + "\n")
    return path


__all__ = ["SimResult", "TruthProjections", "simulate", "run_sim", "written_rigs", "list_scenarios"]
