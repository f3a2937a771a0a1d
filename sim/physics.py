"""Every physical effect the simulator models, with its magnitude, switchable one by one.

A :class:`Physics` is a frozen dataclass: each effect is switched off by a ``False`` flag or a
zero magnitude (``dataclasses.replace(physics, background_rate_hz=0.0)``), and
:meth:`Physics.ideal` switches every nuisance off at once (noise-free IMU, no vibration, no
latency or jitter, no background, hot pixels or lamp). Random draws (thresholds, latencies,
phases, biases, noise) come from the simulation seed, one independent stream per effect, so
switching one effect off leaves the others' draws unchanged.

What the front end faces with the defaults (paper scenarios, 1300 mcd LEDs at 4-7 m):

- LED spots: Gaussian PSF, sigma = 1.0 px + 1.0 px*m / range (1.14-1.25 px at 7-4 m), pixel
  flux fraction integrated over the pixel area; peak log-step ~1.2 at 7 m (5-6 events at the
  centre pixel), ~1.9 at 4 m (capped at 8). Measured at 3.3-4.5 m (paper-square) and 10 m
  (mars-far): 25-50 pixels and 70-220 events per edge (~4 per pixel), i.e. 0.5-0.8 Mev/s in
  total with all 7 LEDs in view; the +-1.3 px vibration wobble spreads a spot over ~70-90
  pixels per second.
- Event model: per-pixel contrast threshold C ~ N(0.20, 0.03) (clipped to [0.08, 0.5]), fixed
  per pixel; n = min(floor(|dL| / C), 8) same-polarity events per edge.
- Timing of the k-th event of a burst: t_edge + per-pixel latency (lognormal, median 120 us,
  ~80-250 us, slower on darker background) + 50 us more for OFF than ON + photoreceptor rise
  ``-tau * ln(1 - k C / |dL|)`` with tau = 100 us (dim pixels fire later; capped at 3 tau) +
  jitter N(0, 30 us) per event (never below 0.2 x the median latency); a refractory period of
  25 us per pixel then delays events that come too close (delay, not drop). Measured
  first-event latency per pixel and edge: ON median ~150-180 us (p5 ~75 us, p95 ~340 us), OFF
  ~50 us later; events of one burst ~35-55 us apart (median). Consequence for frequency
  detection: OFF->ON (first event of each run) measures T/2 - ~45 us, i.e. +2 % at 200 Hz ...
  +6 % at 600 Hz; ON->ON (or OFF->OFF) whole periods are unbiased (but a moving or wobbling
  spot's edge pixels miss edges, so take the median).
- LEDs: 50 % duty square waves, random phase per LED, frequency error N(0, 1e-4) relative (the
  rig keeps the nominal value), 2 us rms edge jitter (microcontroller timer interrupts).
- Background activity: 0.2 Hz/pixel mean (lognormal per-pixel rate, sigma 0.5), random
  polarity, ~60 kev/s on a 640x480 sensor; 8 hot pixels at 100-3000 Hz (log-uniform), random
  polarity; a mains lamp: a ~10x10 px blob fixed on the sensor (default centre (560, 60)), its
  light rippling at 100 Hz (rectified 50 Hz mains, sinusoidal ripple of depth m = 0.6),
  ~4-6 ON then ~4-6 OFF events per pixel every 10 ms (~75 kev/s from ~80 pixels); OFF->ON run
  starts read ~100-140 Hz, ON->ON 100 Hz.
- Motion: motor vibration is real motion (in ground truth and IMU): attitude wobble of 0.1 deg
  amplitude per body axis at frequencies drawn in 20-60 Hz (~1.3 px image shake at 772 px focal
  length; gyro sees it as 0.2-0.7 rad/s rate oscillations), linear vibration 0.3 m/s^2 amplitude
  per axis at 30-60 Hz (a few micrometres).
- IMU (MTi-670 class, values from the rig): white noise density -> discrete sigma = density *
  sqrt(rate); initial constant bias per axis N(0, 0.1 deg/s) gyro and N(0, 3 mg) accelerometer,
  plus the rig's bias random walk. Point samples (no anti-alias filter, no scale-factor errors).
- Rover tilt (``rover_tilt_deg = (roll, pitch)``, default level): the rover stands on a slope, so
  true gravity in L is ``g * Rx(roll) Ry(pitch) [0, 0, -1]`` (active rotations about L's x, then
  L's y; :func:`gravity_direction`), not along L's -z. The UAV's thrust and attitude and the IMU's
  specific force follow that true gravity; the rig written to the recording keeps what the
  scenario's rig says (level unless it declares ``gravity_direction_L``), and ``rig_true.toml``
  beside it then holds the truth. Way-points, the ground idle and the vertical take-off stay in L's
  coordinates (the UAV flies relative to the sloped rover, "up" being L's z).

- Textured ground (``texture_rate_mevs``, default 0 = none): L's z = 0 plane carries a seeded
  procedural log radiance (:mod:`sim.texture`) whose events the camera's motion and vibration make
  through the same per-pixel thresholds, latency, OFF delay, jitter and refractory period as the
  LEDs'; its contrast is set so that the run's mean texture rate meets the target (within ~20 %;
  ``scenario.json``'s ``texture.achieved_mevs``). The LEDs' spots occlude it.

Not modelled (each is a known gap): the rover's body (the ground shows through it) and any
texture above the ground (sky, horizon, shadows), a driving rover's ground (L's ground moves with
it), motion of the spot between edges, LED emission pattern (the LEDs radiate isotropically),
ON/OFF threshold asymmetry, IMU scale factor/misalignment/saturation, readout bandwidth limits.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from nvbm.messages.rig import DOWN_L

from .errors import SimError

#: Mean threshold used to calibrate ``contrast_gain`` (documented in the module docstring).
_NOMINAL_C = 0.2

#: Largest rover roll or pitch accepted, degrees: no rover parks on a steeper slope, and beyond it
#: the trajectory's heading (horizontal in L) could come close to the thrust axis.
MAX_TILT_DEG = 45.0

#: Fields that may be negative (signed angles).
_SIGNED = ("rover_tilt_deg",)


def gravity_direction(roll_deg: float, pitch_deg: float) -> tuple[float, float, float]:
    """Unit direction of gravity in L for a rover rolled by ``roll_deg`` about L's x and pitched by
    ``pitch_deg`` about L's y: ``Rx(roll) Ry(pitch) [0, 0, -1]`` (exactly ``(0, 0, -1)`` when level)."""
    if roll_deg == 0.0 and pitch_deg == 0.0:
        return DOWN_L
    r, p = math.radians(roll_deg), math.radians(pitch_deg)
    # Ry(p) [0,0,-1] = [-sin p, 0, -cos p]; then Rx(r)
    x, y, z = -math.sin(p), 0.0, -math.cos(p)
    return (x, math.cos(r) * y - math.sin(r) * z, math.sin(r) * y + math.cos(r) * z)


@dataclass(frozen=True)
class Physics:
    """Switches and magnitudes of every simulated effect (units in each field's comment)."""

    # --- LEDs ---------------------------------------------------------------------------------
    led_frequency_error_rel: float = 1e-4  # std of the relative frequency error per LED (0 = exact)
    led_random_phase: bool = True  # random phase per LED; False = all rise at t = 0
    led_duty: float = 0.5  # fraction of the period the LED is on
    led_edge_jitter_s: float = 2e-6  # rms jitter of each LED edge, seconds

    # --- optics: spot ----------------------------------------------------------------------------
    psf_sigma_px: float = 1.0  # Gaussian PSF sigma in focus (far), pixels
    defocus_px_m: float = 1.0  # extra sigma = defocus_px_m / range_m (bigger when closer), px*m
    #: LED light on a pixel relative to its background light =
    #: contrast_gain * (I_mcd / range_m^2) * (fraction of the PSF falling on that pixel);
    #: 0.75 makes 1300 mcd at 7 m a log step of ~1.2 at the spot's centre pixel.
    contrast_gain: float = 0.75
    background_nonuniformity: float = 0.3  # relative spatial variation of the background light (0 = flat)

    # --- pixel: thresholds, bursts -------------------------------------------------------------
    threshold_mean: float = _NOMINAL_C  # log-intensity contrast threshold C
    threshold_sigma: float = 0.03  # per-pixel spread of C (fixed pattern), 0 = identical pixels
    burst_cap: int = 8  # at most this many events per pixel per edge

    # --- pixel: timing ---------------------------------------------------------------------------
    latency_s: float = 120e-6  # median per-pixel fixed latency, seconds (0 = none)
    latency_pixel_spread: float = 0.25  # lognormal sigma of the per-pixel latency (0 = identical)
    latency_off_extra_s: float = 50e-6  # OFF events come this much later than ON, seconds
    rise_tau_s: float = 100e-6  # photoreceptor time constant spreading a burst, seconds (0 = instant)
    jitter_s: float = 30e-6  # per-event timing jitter std, seconds
    refractory_s: float = 25e-6  # minimum time between two events of one pixel, seconds

    # --- background activity -----------------------------------------------------------------
    background_rate_hz: float = 0.2  # mean noise event rate per pixel, Hz (0 = none)
    background_rate_spread: float = 0.5  # lognormal sigma of the per-pixel noise rate
    hot_pixels: int = 8  # number of hot pixels (0 = none)
    hot_rate_hz: tuple[float, float] = (100.0, 3000.0)  # log-uniform range of the hot pixels' rates
    lamp: bool = True  # a mains lamp blob fixed on the sensor
    lamp_center_px: tuple[float, float] = (560.0, 60.0)  # (u, v) of the lamp blob, pixels
    lamp_radius_px: float = 5.0  # the blob's radius, pixels (~10x10 px)
    lamp_level: float = 20.0  # peak lamp light relative to the background at its centre
    lamp_modulation: float = 0.6  # ripple depth m in I0 (1 + m cos(2 pi 2 f_mains t)) / (1 + m)
    mains_hz: float = 50.0  # mains frequency (the lamp flickers at twice this)

    # --- scene -------------------------------------------------------------------------------
    occlusions: bool = True  # apply the scenario's occlusion intervals
    #: target mean event rate of the textured ground (sim.texture), Mev/s; the generator sets the
    #: texture's contrast to meet it (within ~20 %). 0 = no texture (the ground is flat).
    texture_rate_mevs: float = 0.0

    # --- motion ------------------------------------------------------------------------------
    vibration_deg: float = 0.1  # attitude wobble amplitude per body axis, degrees (0 = none)
    vibration_hz: tuple[float, float] = (20.0, 60.0)  # range the wobble frequencies are drawn from
    vibration_accel_mps2: float = 0.3  # linear vibration acceleration amplitude per axis, m/s^2
    vibration_accel_hz: tuple[float, float] = (30.0, 60.0)  # its frequency range, Hz
    wander: bool = True  # slow hover wander (position and yaw) of the trajectory spec

    # --- IMU -----------------------------------------------------------------------------------
    imu_noise: bool = True  # white noise at the rig's densities
    imu_bias: bool = True  # constant initial bias drawn from the seed
    imu_bias_walk: bool = True  # bias random walk at the rig's rates
    gyro_bias_sigma_rad_s: float = 1.75e-3  # std of the initial gyro bias per axis (0.1 deg/s)
    accel_bias_sigma_mps2: float = 0.03  # std of the initial accelerometer bias per axis (3 mg)

    # --- rover -------------------------------------------------------------------------------
    rover_tilt_deg: tuple[float, float] = (0.0, 0.0)  # (roll about L's x, pitch about L's y), degrees

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or f.name in _SIGNED:
                continue
            vals = v if isinstance(v, tuple) else (v,)
            for x in vals:
                if not isinstance(x, (int, float)) or x != x or x < 0 or x == float("inf"):
                    raise SimError(f"Physics.{f.name}: expected finite numbers >= 0, got {v!r}")
        if not 0.0 < self.led_duty < 1.0:
            raise SimError(f"Physics.led_duty: expected a fraction in (0, 1), got {self.led_duty!r}")
        if self.threshold_mean <= 0.0:
            raise SimError(f"Physics.threshold_mean: expected > 0, got {self.threshold_mean!r}")
        if self.burst_cap < 1 or int(self.burst_cap) != self.burst_cap:
            raise SimError(f"Physics.burst_cap: expected an integer >= 1, got {self.burst_cap!r}")
        if self.psf_sigma_px <= 0.0:
            raise SimError(f"Physics.psf_sigma_px: expected > 0, got {self.psf_sigma_px!r}")
        if self.lamp_modulation >= 1.0:
            raise SimError(f"Physics.lamp_modulation: expected a fraction in [0, 1), got {self.lamp_modulation!r}")
        tilt = self.rover_tilt_deg
        if isinstance(tilt, list):
            tilt = tuple(tilt)
            object.__setattr__(self, "rover_tilt_deg", tilt)
        if (not isinstance(tilt, tuple) or len(tilt) != 2
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                           and abs(x) < MAX_TILT_DEG for x in tilt)):
            raise SimError(f"Physics.rover_tilt_deg: expected (roll, pitch) in degrees, each finite and within "
                           f"+-{MAX_TILT_DEG:g}, got {tilt!r}")
        for name in ("hot_rate_hz", "vibration_hz", "vibration_accel_hz"):
            lo, hi = getattr(self, name)
            if lo > hi or lo <= 0.0:
                raise SimError(f"Physics.{name}: expected a range (low, high) with 0 < low <= high, got {(lo, hi)!r}")

    @classmethod
    def ideal(cls) -> "Physics":
        """Every nuisance off: exact LEDs, no latency/jitter/refractory, no background, hot pixels,
        lamp, vibration, wander or IMU errors. Thresholds are uniform; occlusions still apply."""
        return cls(
            led_frequency_error_rel=0.0,
            led_edge_jitter_s=0.0,
            background_nonuniformity=0.0,
            threshold_sigma=0.0,
            latency_s=0.0,
            latency_pixel_spread=0.0,
            latency_off_extra_s=0.0,
            rise_tau_s=0.0,
            jitter_s=0.0,
            refractory_s=0.0,
            background_rate_hz=0.0,
            hot_pixels=0,
            lamp=False,
            vibration_deg=0.0,
            vibration_accel_mps2=0.0,
            wander=False,
            imu_noise=False,
            imu_bias=False,
            imu_bias_walk=False,
        )

    @property
    def gravity_direction_L(self) -> tuple[float, float, float]:
        """True gravity's unit direction in L (:func:`gravity_direction` of ``rover_tilt_deg``)."""
        return gravity_direction(*self.rover_tilt_deg)

    def switches(self) -> dict:
        """All fields as a JSON-friendly dict (tuples become lists)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}
