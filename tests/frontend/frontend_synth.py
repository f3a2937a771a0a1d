"""Synthetic event streams for the front-end tests and ``bench/clustering.py``.

Not a simulator (that is ``sim/``): a small, seeded, vectorised generator of what a DVS pixel array
reports when it looks at square-wave LEDs, written to exercise the transition detector and the
clustering with the artefacts of a real sensor:

- each LED edge at a lit pixel fires a *burst* of 2-6 same-polarity events spaced 20-50 us;
- ON and OFF edges have different latencies (OFF ~50 us later), plus per-event jitter;
- dim pixels at the rim of a spot fire shorter bursts and miss some edges;
- Poisson background noise (random pixel, random polarity), a few hot pixels, a 100 Hz mains blob.

Everything is a pure function of its arguments and a ``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nvbm.messages.events import EVENT_DTYPE


@dataclass(frozen=True)
class Led:
    """A square-wave LED imaged as a Gaussian spot.

    ``u, v``: spot centre at ``t = 0`` (raw pixels, pixel centres at integer coordinates);
    ``sigma_px``: spot radius (Gaussian sigma); pixels with relative intensity >= ``threshold`` fire;
    ``vel_px_s``: image velocity (px/s); ``phase_s``: time of a rising edge; ``duty``: ON fraction.
    """

    freq_hz: float
    u: float
    v: float
    sigma_px: float = 2.5
    threshold: float = 0.15
    phase_s: float = 0.0
    duty: float = 0.5
    vel_px_s: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class SensorModel:
    """Event-generation artefacts (times in seconds)."""

    burst_min: int = 2
    burst_max: int = 6
    spacing_s: tuple[float, float] = (20e-6, 50e-6)
    latency_on_s: float = 100e-6
    latency_off_s: float = 150e-6
    jitter_s: float = 30e-6
    miss_prob_rim: float = 0.1  # probability that a rim pixel (intensity ~ threshold) misses an edge


def _square_edges(freq_hz: float, phase_s: float, duty: float, t0: float, t1: float):
    """Times (K,) and polarities (K,) of the square wave's edges in [t0 - 2T, t1)."""
    T = 1.0 / freq_hz
    k0 = int(np.floor((t0 - phase_s) / T)) - 2
    k1 = int(np.ceil((t1 - phase_s) / T)) + 1
    k = np.arange(k0, k1)
    rise = phase_s + k * T
    fall = rise + duty * T
    t = np.stack([rise, fall], axis=1).ravel()
    p = np.tile(np.array([1, 0], dtype=np.uint8), k.size)
    keep = t < t1
    return t[keep], p[keep]


def led_events(
    rng: np.random.Generator,
    led: Led,
    t0: float,
    t1: float,
    sensor: SensorModel = SensorModel(),
    *,
    width: int = 640,
    height: int = 480,
) -> np.ndarray:
    """Events of one LED in ``[t0, t1)``, time-ordered ``EVENT_DTYPE``."""
    et, ep = _square_edges(led.freq_hz, led.phase_s, led.duty, t0, t1)
    # spot centre at each edge
    cu = led.u + led.vel_px_s[0] * et
    cv = led.v + led.vel_px_s[1] * et
    reach = led.sigma_px * np.sqrt(-2.0 * np.log(led.threshold)) + 1.0
    xs = np.arange(int(np.floor(cu.min() - reach)), int(np.ceil(cu.max() + reach)) + 1)
    ys = np.arange(int(np.floor(cv.min() - reach)), int(np.ceil(cv.max() + reach)) + 1)
    xs = xs[(xs >= 0) & (xs < width)]
    ys = ys[(ys >= 0) & (ys < height)]
    if xs.size == 0 or ys.size == 0 or et.size == 0:
        return np.empty(0, EVENT_DTYPE)
    px, py = np.meshgrid(xs, ys)
    px, py = px.ravel(), py.ravel()
    # intensity of each (edge, pixel)
    d2 = (px[None, :] - cu[:, None]) ** 2 + (py[None, :] - cv[:, None]) ** 2
    inten = np.exp(-0.5 * d2 / led.sigma_px**2)
    lit = inten >= led.threshold
    rel = np.clip((inten - led.threshold) / (1.0 - led.threshold), 0.0, 1.0)  # 0 at rim, 1 at centre
    miss = rng.random(inten.shape) < sensor.miss_prob_rim * (1.0 - rel) ** 2
    fire = lit & ~miss
    ke, kp = np.nonzero(fire)
    # burst length grows with intensity
    span = sensor.burst_max - sensor.burst_min
    nb = sensor.burst_min + np.floor(rel[ke, kp] * (span + 0.999)).astype(int)
    nb = np.clip(nb + rng.integers(-1, 2, size=nb.size), 1, sensor.burst_max)
    pol = ep[ke]
    lat = np.where(pol == 1, sensor.latency_on_s, sensor.latency_off_s)
    start = et[ke] + lat + rng.normal(0.0, sensor.jitter_s, size=ke.size)
    # expand bursts: event j of burst b at start_b + sum of j spacings
    rep = np.repeat(np.arange(ke.size), nb)
    first = np.repeat(np.cumsum(nb) - nb, nb)
    j = np.arange(rep.size) - first
    gaps = rng.uniform(sensor.spacing_s[0], sensor.spacing_s[1], size=rep.size)
    gaps[j == 0] = 0.0
    # cumulative spacing within each burst
    cs = np.cumsum(gaps)
    cs -= np.repeat(cs[np.cumsum(nb) - nb], nb)
    t = start[rep] + cs
    ev = np.empty(rep.size, EVENT_DTYPE)
    ev["t"], ev["x"], ev["y"], ev["p"] = t, px[kp][rep], py[kp][rep], pol[rep]
    ev = ev[(t >= t0) & (t < t1)]
    return ev[np.argsort(ev["t"], kind="stable")]


def noise_events(
    rng: np.random.Generator, rate_hz: float, t0: float, t1: float, *, width: int = 640, height: int = 480,
    pixels: np.ndarray | None = None,
) -> np.ndarray:
    """Poisson events at ``rate_hz`` in total, random polarity, uniform over the sensor or over
    ``pixels`` (P, 2)."""
    n = rng.poisson(rate_hz * (t1 - t0))
    ev = np.empty(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.uniform(t0, t1, size=n))
    if pixels is None:
        ev["x"] = rng.integers(0, width, size=n)
        ev["y"] = rng.integers(0, height, size=n)
    else:
        k = rng.integers(0, pixels.shape[0], size=n)
        ev["x"], ev["y"] = pixels[k, 0], pixels[k, 1]
    ev["p"] = rng.integers(0, 2, size=n)
    return ev


def scene_events(
    rng: np.random.Generator,
    leds: list[Led],
    t0: float,
    t1: float,
    sensor: SensorModel = SensorModel(),
    *,
    width: int = 640,
    height: int = 480,
    background_hz: float = 20_000.0,
    hot_pixels: int = 3,
    hot_rate_hz: float = 2_000.0,
    mains: tuple[float, float] | None = (500.0, 400.0),
    mains_hz: float = 100.0,
) -> np.ndarray:
    """LEDs + background + hot pixels + a mains-flicker blob, merged in time order."""
    parts = [led_events(rng, led, t0, t1, sensor, width=width, height=height) for led in leds]
    parts.append(noise_events(rng, background_hz, t0, t1, width=width, height=height))
    if hot_pixels:
        hp = np.stack([rng.integers(0, width, hot_pixels), rng.integers(0, height, hot_pixels)], axis=1)
        parts.append(noise_events(rng, hot_rate_hz * hot_pixels, t0, t1, pixels=hp))
    if mains is not None:
        lamp = Led(mains_hz, mains[0], mains[1], sigma_px=6.0, threshold=0.3, phase_s=rng.uniform(0, 0.01))
        msensor = SensorModel(burst_min=1, burst_max=3, jitter_s=300e-6)
        parts.append(led_events(rng, lamp, t0, t1, msensor, width=width, height=height))
    ev = np.concatenate(parts)
    return ev[np.argsort(ev["t"], kind="stable")]


def transition_like_freqs(
    rng: np.random.Generator, freqs_hz, counts, *, jitter_s: float = 30e-6, noise: int = 0,
    noise_band=(100.0, 1000.0), mains: int = 0, periods: int | tuple[int, int] = 1,
) -> np.ndarray:
    """A window's worth of transition frequencies without events.

    Each LED's transitions are ``f = k / (k T + e)`` with ``e ~ N(0, sqrt(2) jitter)`` (two jittered
    edges bound k periods, as ``TransitionDetector`` measures) and ``k`` drawn uniformly in
    ``periods = (lo, hi)`` (an int p means ``(1, p)``); ``counts`` per LED; ``noise`` uniform
    outliers over ``noise_band``; ``mains`` samples near 100 Hz (one-sided, as the 10 ms period
    limit cuts them).
    """
    parts = []
    for f, n in zip(freqs_hz, counts):
        lo, hi = (1, periods) if isinstance(periods, int) else periods
        k = rng.integers(lo, hi + 1, size=n)
        dt = k / f + rng.normal(0.0, np.sqrt(2.0) * jitter_s, size=n)
        parts.append(k / dt)
    if noise:
        parts.append(rng.uniform(noise_band[0], noise_band[1], size=noise))
    if mains:
        parts.append(1.0 / (0.01 - np.abs(rng.normal(0.0, 300e-6, size=mains))))
    out = np.concatenate(parts) if parts else np.empty(0)
    return rng.permutation(out)
