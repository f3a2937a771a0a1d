"""Event-camera model of flickering LEDs, background activity, hot pixels and a mains lamp.

Streams in time chunks: :class:`EventStream` turns each chunk [t0, t1) into a time-sorted
``EVENT_DTYPE`` array plus a per-event source label (:data:`SRC_NOISE`, :data:`SRC_HOT`,
:data:`SRC_LAMP`, or the landmark id for LED events). Events generated in a chunk whose time
(edge + latency) falls after t1 are carried to the next one, so chunks are globally ordered and
a 10-minute run never holds more than a chunk of events.

The model (numbers and the realism they give are in :mod:`sim.physics`):

1. LED i is a square wave of frequency ``f_i (1 + eps_i)``, duty ``led_duty``, phase ``phi_i``;
   each rising/falling edge is processed at once for all the pixels of its spot.
2. At each edge the LED is projected through the rig camera (``p_C = R_CB p_B + t_CB`` with the
   true ``T_LB`` at the edge time; radial-tangential distortion from the rig). Behind the camera
   (z < 0.1 m), outside the sensor (plus the spot's radius), or occluded: no events.
3. Spot: flux ``contrast_gain * I_mcd / r^2`` (inverse square law, r the camera-LED distance)
   spread by a Gaussian PSF of sigma ``psf_sigma_px + defocus_px_m / r`` integrated over each
   pixel's area; the log step at a pixel with background B is ``dL = log((B + I psf) / B)``.
4. Pixel: ``n = min(floor(|dL| / C_pix), burst_cap)`` events of the edge's polarity (ON rising,
   OFF falling); the k-th at ``t_edge + lat_pix + [OFF] latency_off_extra_s
   - rise_tau_s * ln(1 - k C / |dL|) + N(0, jitter_s)``; the per-pixel reference is taken to
   reset at each edge (stateless; no events from spot motion between edges).
5. Refractory: per pixel, events closer than ``refractory_s`` are delayed (t_i >= t_{i-1} + r),
   across sources and across chunks.
6. Background activity (Poisson, lognormal per-pixel rates, random polarity), hot pixels
   (Poisson at high rates, random polarity) and a lamp blob fixed on the sensor whose light
   ripples at twice the mains frequency, ``I0 (1 + m cos(2 pi 2 f_mains t)) / (1 + m)``; each lamp
   pixel fires at the exact times its log intensity crosses its reference lattice (see
   :func:`lamp_events`). Its OFF->ON run-start transitions read ~100-140 Hz and its ON->ON
   periods 100 Hz. (A lamp whose light followed a sharp-troughed ``|sin|`` would read 160-220 Hz
   OFF->ON: the flat top delays the first OFF event.)

Pixel coordinates: x = column (u), y = row (v), pixel centres at integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np
from numba import njit
from scipy.special import ndtr

from nvbm.messages.camera import distort_normalized, undistort_normalized
from nvbm.messages.events import EVENT_DTYPE
from nvbm.messages.rig import Rig

from .physics import Physics
from .trajectory import Trajectory

#: Source labels of non-LED events (LED events carry their landmark id, >= 0 in rigs we build).
SRC_NOISE = -1
SRC_HOT = -2
SRC_LAMP = -3
SRC_TEXTURE = -4  # the textured ground (sim.texture)

_MIN_Z_M = 0.1
_MAX_RISE_RATIO = 0.95  # caps the photoreceptor rise term at -ln(0.05) = 3 tau
_MAX_SPOT_RADIUS = 10
_MIN_LATENCY_FRACTION = 0.2

_STREAM_MAPS = 301
_STREAM_LEDS = 302
_STREAM_HOT = 303
_STREAM_CHUNK = 310


# ---------------------------------------------------------------------------------------------
# Fixed per-seed state


@dataclass(frozen=True)
class SensorMaps:
    """Fixed-pattern pixel properties, flat arrays of length H*W (index = y * W + x)."""

    width: int
    height: int
    threshold: np.ndarray  # contrast threshold C per pixel (log units)
    latency_s: np.ndarray  # fixed latency per pixel, seconds
    background: np.ndarray  # background light per pixel (relative, mean 1)
    ba_cdf: np.ndarray  # normalised cumulative background-activity rate per pixel
    ba_total_hz: float  # sum of the background-activity rates, Hz
    hot_pix: np.ndarray  # (K,) flat indices of hot pixels
    hot_rate_hz: np.ndarray  # (K,) their rates, Hz
    lamp_pix: np.ndarray  # (M,) flat indices of the lamp blob
    lamp_level: np.ndarray  # (M,) peak lamp light relative to the background scale at each pixel
    lamp_offset: np.ndarray  # (M,) each lamp pixel's reference lattice offset, log units
    mains_hz: float  # actual mains frequency (nominal + small error), Hz
    mains_phase: float  # radians

    @property
    def min_flux(self) -> float:
        """LED light below this fires no pixel (the lowest threshold on the darkest background)."""
        return float(np.expm1(self.threshold.min()) * self.background.min()) if len(self.threshold) else 0.0


def make_sensor_maps(rig: Rig, physics: Physics, seed: int) -> SensorMaps:
    """Draw the sensor's fixed pattern (thresholds, latencies, background, hot pixels, lamp)."""
    W, H = rig.camera.width, rig.camera.height
    n = W * H
    rng = np.random.default_rng([seed, _STREAM_MAPS])
    yy, xx = np.mgrid[0:H, 0:W]
    # smooth background: a few low spatial frequencies (vignetting-like variation)
    bg = np.zeros((H, W))
    for _ in range(4):
        kx, ky = rng.uniform(0.5, 2.5, size=2) * 2.0 * np.pi / np.array([W, H])
        bg += np.cos(kx * xx + ky * yy + rng.uniform(0, 2 * np.pi))
    bg = 1.0 + physics.background_nonuniformity * bg / 2.0
    bg = np.clip(bg, 0.3, None).ravel()
    thr = physics.threshold_mean + physics.threshold_sigma * rng.standard_normal(n)
    thr = np.clip(thr, 0.4 * physics.threshold_mean, 2.5 * physics.threshold_mean)
    lat = physics.latency_s * np.exp(physics.latency_pixel_spread * rng.standard_normal(n)) / np.sqrt(bg)
    s = physics.background_rate_spread
    ba = physics.background_rate_hz * np.exp(s * rng.standard_normal(n) - 0.5 * s * s)
    ba_total = float(ba.sum())
    ba_cdf = np.cumsum(ba) / ba_total if ba_total > 0 else np.zeros(n)
    rng_h = np.random.default_rng([seed, _STREAM_HOT])
    k = int(physics.hot_pixels)
    hot_pix = rng_h.choice(n, size=k, replace=False) if k else np.zeros(0, dtype=np.int64)
    lo, hi = physics.hot_rate_hz
    hot_rate = np.exp(rng_h.uniform(np.log(lo), np.log(hi), size=k))
    if physics.lamp and physics.lamp_level > 0:
        cu, cv = physics.lamp_center_px
        r = max(physics.lamp_radius_px, 0.5)
        d2 = (xx - cu) ** 2 + (yy - cv) ** 2
        inside = (d2 <= r * r).ravel()
        lamp_pix = np.flatnonzero(inside)
        lamp_level = physics.lamp_level * np.exp(-d2.ravel()[lamp_pix] / (2.0 * (0.6 * r) ** 2))
    else:
        lamp_pix, lamp_level = np.zeros(0, dtype=np.int64), np.zeros(0)
    lamp_offset = rng_h.uniform(0.0, 1.0, len(lamp_pix)) * thr[lamp_pix]
    mains = physics.mains_hz * (1.0 + 2e-4 * rng_h.standard_normal())
    return SensorMaps(
        W, H, thr, lat, bg, ba_cdf, ba_total, hot_pix.astype(np.int64), hot_rate,
        lamp_pix.astype(np.int64), lamp_level, lamp_offset, float(mains), float(rng_h.uniform(0, 2 * np.pi)),
    )


@dataclass(frozen=True)
class LedSet:
    """The LEDs as simulated: true frequencies and phases (the rig keeps nominal frequencies)."""

    ids: np.ndarray  # (N,) landmark ids
    positions_L: np.ndarray  # (N, 3) metres
    freq_hz: np.ndarray  # (N,) true frequencies, Hz
    phase: np.ndarray  # (N,) rising edges at (n + phase) / freq
    intensity_mcd: np.ndarray  # (N,) luminous intensity, mcd
    duty: float


def make_leds(rig: Rig, physics: Physics, intensity_mcd: float, seed: int) -> LedSet:
    rng = np.random.default_rng([seed, _STREAM_LEDS])
    n = len(rig.landmarks)
    eps = rng.standard_normal(n) * physics.led_frequency_error_rel
    phase = rng.uniform(0.0, 1.0, size=n)
    if not physics.led_random_phase:
        phase = np.zeros(n)
    return LedSet(
        ids=rig.landmark_ids,
        positions_L=rig.landmark_positions,
        freq_hz=rig.frequencies_hz * (1.0 + eps),
        phase=phase,
        intensity_mcd=np.full(n, float(intensity_mcd)),
        duty=physics.led_duty,
    )


# ---------------------------------------------------------------------------------------------
# Projection


def ideal_bounds(rig: Rig, margin: float = 1.15) -> tuple[float, float]:
    """Half-extents (|x|, |y|) of normalised (undistorted) coordinates the sensor can see, with a
    margin: points beyond are out of view (and would be where the distortion polynomial folds)."""
    c = rig.camera
    corners = np.array([[-0.5, -0.5], [c.width - 0.5, -0.5], [-0.5, c.height - 0.5], [c.width - 0.5, c.height - 0.5]])
    xy_d = np.stack([(corners[:, 0] - c.cx) / c.fx, (corners[:, 1] - c.cy) / c.fy], axis=1)
    xy = undistort_normalized(xy_d, c.dist) if c.has_distortion else xy_d
    return float(np.abs(xy[:, 0]).max() * margin), float(np.abs(xy[:, 1]).max() * margin)


def camera_points(traj: Trajectory, rig: Rig, t: np.ndarray, P_L: np.ndarray) -> np.ndarray:
    """Fixed points (N, 3) in L seen from the camera at times t (T,): (T, N, 3) in C, metres."""
    R = traj.rotation(t)
    p = traj.position(t)
    ci = rig.camera_imu
    p_B = np.einsum("tji,tnj->tni", R, P_L[None, :, :] - p[:, None, :])  # R_LB^T (P_L - p_LB)
    return p_B @ ci.R_CB.T + ci.t_CB


def camera_points_at(traj: Trajectory, rig: Rig, t: np.ndarray, P_L: np.ndarray) -> np.ndarray:
    """One point per time: (T, 3) points in L at times (T,) -> (T, 3) in C, metres."""
    R = traj.rotation(t)
    p = traj.position(t)
    ci = rig.camera_imu
    p_B = np.einsum("tji,tj->ti", R, P_L - p)
    return p_B @ ci.R_CB.T + ci.t_CB


def project(rig: Rig, p_C: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Project camera-frame points (..., 3).

    Returns raw (distorted) pixels u, v, ideal (undistorted) pixels u0, v0 and ``front`` (bool:
    in front of the camera and within the visible cone, where the projection is meaningful).
    Outside ``front`` the pixels are NaN.
    """
    c = rig.camera
    z = p_C[..., 2]
    bx, by = ideal_bounds(rig)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = p_C[..., 0] / z
        y = p_C[..., 1] / z
    front = (z > _MIN_Z_M) & (np.abs(x) <= bx) & (np.abs(y) <= by)
    x = np.where(front, x, np.nan)
    y = np.where(front, y, np.nan)
    u0, v0 = c.fx * x + c.cx, c.fy * y + c.cy
    if c.has_distortion:
        xy = distort_normalized(np.stack([x.ravel(), y.ravel()], axis=1), c.dist)
        xd, yd = xy[:, 0].reshape(x.shape), xy[:, 1].reshape(y.shape)
    else:
        xd, yd = x, y
    return c.fx * xd + c.cx, c.fy * yd + c.cy, u0, v0, front


def in_sensor(rig: Rig, u: np.ndarray, v: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
    """Pixel (u, v) within the sensor grown by ``margin_px`` (NaN -> False)."""
    c = rig.camera
    with np.errstate(invalid="ignore"):
        return (
            (u >= -0.5 - margin_px) & (u <= c.width - 0.5 + margin_px)
            & (v >= -0.5 - margin_px) & (v <= c.height - 0.5 + margin_px)
        )


# ---------------------------------------------------------------------------------------------
# Event sources (each returns raw, unsorted t, pix, pol, src)


def led_edges(leds: LedSet, physics: Physics, t0: float, t1: float, rng: np.random.Generator):
    """Edges in [t0, t1): (E,) LED index, (E,) time s, (E,) rising bool, sorted by time."""
    idx, ts, rise = [], [], []
    for i, (f, ph) in enumerate(zip(leds.freq_hz, leds.phase)):
        for offset, is_rise in ((0.0, True), (leds.duty, False)):
            n0 = int(np.ceil(t0 * f - ph - offset))
            n1 = int(np.ceil(t1 * f - ph - offset))
            n = np.arange(n0, n1, dtype=np.float64)
            te = (n + ph + offset) / f
            idx.append(np.full(len(n), i))
            ts.append(te)
            rise.append(np.full(len(n), is_rise))
    idx, ts, rise = np.concatenate(idx), np.concatenate(ts), np.concatenate(rise)
    if physics.led_edge_jitter_s > 0:
        ts = ts + rng.standard_normal(len(ts)) * physics.led_edge_jitter_s
    order = np.argsort(ts, kind="stable")
    return idx[order], ts[order], rise[order]


def _burst_times(t_base, pix, ratio, off, maps: SensorMaps, physics: Physics, rng):
    """Event times after latency, rise and jitter.

    ``ratio`` = k C / |dL| for the k-th event of a burst (None: the time is already the exact
    crossing, no rise term); ``off`` (bool) adds the OFF latency."""
    t = t_base + maps.latency_s[pix] + off * physics.latency_off_extra_s
    if ratio is not None and physics.rise_tau_s > 0:
        t = t - physics.rise_tau_s * np.log1p(-np.minimum(ratio, _MAX_RISE_RATIO))
    if physics.jitter_s > 0:
        jit = rng.standard_normal(len(t)) * physics.jitter_s
        # a pixel cannot answer faster than a fraction of its latency: jitter does not go below it
        t = np.maximum(t + jit, t_base + _MIN_LATENCY_FRACTION * physics.latency_s + 1e-7)
    return t


def led_spot_events(
    traj: Trajectory,
    rig: Rig,
    leds: LedSet,
    maps: SensorMaps,
    physics: Physics,
    edges: tuple[np.ndarray, np.ndarray, np.ndarray],
    rng: np.random.Generator,
):
    """Events of all the given LED edges: (t, pix, pol, src) unsorted, src = landmark id."""
    led_i, t_e, rising = edges
    empty = (np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.uint8), np.zeros(0, np.int64))
    if len(t_e) == 0:
        return empty
    p_C = camera_points_at(traj, rig, t_e, leds.positions_L[led_i])
    u, v, _, _, front = project(rig, p_C)
    range_m = np.linalg.norm(p_C, axis=-1)
    sigma = physics.psf_sigma_px + physics.defocus_px_m / range_m
    R = int(min(np.ceil(3.5 * np.nanmax(np.where(front, sigma, 0.0), initial=1.0)), _MAX_SPOT_RADIUS))
    ok = front & in_sensor(rig, u, v, margin_px=R)
    if not ok.any():
        return empty
    led_i, t_e, rising, u, v, sigma, r = led_i[ok], t_e[ok], rising[ok], u[ok], v[ok], sigma[ok], range_m[ok]
    W, H = maps.width, maps.height
    o = np.arange(-R, R + 1)
    px = np.rint(u).astype(np.int64)[:, None] + o[None]  # (E, P)
    py = np.rint(v).astype(np.int64)[:, None] + o[None]
    s = sigma[:, None]
    gx = ndtr((px + 0.5 - u[:, None]) / s) - ndtr((px - 0.5 - u[:, None]) / s)
    gy = ndtr((py + 0.5 - v[:, None]) / s) - ndtr((py - 0.5 - v[:, None]) / s)
    flux = physics.contrast_gain * leds.intensity_mcd[led_i] / r**2
    A = flux[:, None, None] * gy[:, :, None] * gx[:, None, :]  # (E, P, P)
    inside = ((px >= 0) & (px < W))[:, None, :] & ((py >= 0) & (py < H))[:, :, None]
    pix = np.clip(py, 0, H - 1)[:, :, None] * W + np.clip(px, 0, W - 1)[:, None, :]
    e_idx = np.broadcast_to(np.arange(len(t_e))[:, None, None], A.shape)
    sel = inside & (A >= maps.min_flux)
    A, pix, e_idx = A[sel], pix[sel], e_idx[sel]
    dL = np.log1p(A / maps.background[pix])
    C = maps.threshold[pix]
    n = np.minimum(np.floor(dL / C), physics.burst_cap).astype(np.int64)
    hit = n > 0
    n, pix, e_idx, dL, C = n[hit], pix[hit], e_idx[hit], dL[hit], C[hit]
    if len(n) == 0:
        return empty
    rep = np.repeat(np.arange(len(n)), n)
    starts = np.cumsum(n) - n
    k = np.arange(len(rep)) - starts[rep] + 1
    pix_ev = pix[rep]
    e_ev = e_idx[rep]
    is_off = ~rising[e_ev]
    t = _burst_times(t_e[e_ev], pix_ev, k * C[rep] / dL[rep], is_off, maps, physics, rng)
    return t, pix_ev, (~is_off).astype(np.uint8), leds.ids[led_i[e_ev]].astype(np.int64)


def background_events(maps: SensorMaps, t0: float, t1: float, rng: np.random.Generator):
    """Poisson background activity with random polarity."""
    n = rng.poisson(maps.ba_total_hz * (t1 - t0)) if maps.ba_total_hz > 0 else 0
    pix = np.minimum(np.searchsorted(maps.ba_cdf, rng.uniform(0.0, 1.0, n)), len(maps.ba_cdf) - 1)
    t = rng.uniform(t0, t1, n)
    pol = rng.integers(0, 2, n).astype(np.uint8)
    return t, pix.astype(np.int64), pol, np.full(n, SRC_NOISE, dtype=np.int64)


def hot_pixel_events(maps: SensorMaps, t0: float, t1: float, rng: np.random.Generator):
    counts = rng.poisson(maps.hot_rate_hz * (t1 - t0)) if len(maps.hot_pix) else np.zeros(0, np.int64)
    pix = np.repeat(maps.hot_pix, counts)
    t = rng.uniform(t0, t1, len(pix))
    pol = rng.integers(0, 2, len(pix)).astype(np.uint8)
    return t, pix, pol, np.full(len(pix), SRC_HOT, dtype=np.int64)


def lamp_events(maps: SensorMaps, physics: Physics, t0: float, t1: float, rng: np.random.Generator):
    """Level-crossing events of the lamp blob in [t0, t1).

    Light ``I(t) = I0 (1 + m cos(2 pi 2 f_mains t + ph)) / (1 + m)``: the 100 Hz ripple of
    rectified 50 Hz mains, smoothed to a sinusoid (filament inertia, driver capacitors). Each
    pixel keeps its reference on a lattice ``o + j C`` (offset ``o`` fixed per pixel): rising
    through the ripple it fires ON at ``l_{bot+1} .. l_top``, falling OFF at ``l_{top-1} .. l_bot``
    (``l_bot``/``l_top`` the lowest/highest lattice levels inside [L_min, L_max]) -- the exact DVS
    reference semantics, so a static ripple gives equal ON and OFF counts per half-cycle.
    """
    empty = (np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.uint8), np.zeros(0, np.int64))
    if len(maps.lamp_pix) == 0:
        return empty
    m = physics.lamp_modulation
    B, I0, C, o = maps.background[maps.lamp_pix], maps.lamp_level, maps.threshold[maps.lamp_pix], maps.lamp_offset
    Lmin, Lmax = np.log(B + I0 * (1.0 - m) / (1.0 + m)), np.log(B + I0)
    j_bot = np.ceil((Lmin - o) / C)
    j_top = np.floor((Lmax - o) / C)
    n = np.maximum(j_top - j_bot, 0).astype(np.int64)
    kmax = int(n.max())
    if kmax == 0:
        return empty
    w = 2.0 * np.pi * 2.0 * maps.mains_hz
    ph = maps.mains_phase
    # cycles c: phi = w t + ph - 2 pi c in [0, 2 pi): falling on [0, pi], rising on [pi, 2 pi]
    c0 = int(np.floor((w * t0 + ph) / (2.0 * np.pi))) - 1
    c1 = int(np.ceil((w * t1 + ph) / (2.0 * np.pi)))
    cycles = np.arange(c0, c1 + 1, dtype=np.float64)
    k = np.arange(kmax)
    ok = k[None, :] < n[:, None]  # (M, K)
    out_t, out_pix, out_pol = [], [], []
    for pol in (1, 0):
        j = j_bot[:, None] + 1 + k[None] if pol == 1 else j_top[:, None] - 1 - k[None]
        lev = o[:, None] + j * C[:, None]
        cos_phi = np.clip(((np.exp(lev) - B[:, None]) * (1.0 + m) / I0[:, None] - 1.0) / m, -1.0, 1.0)
        phi = np.arccos(cos_phi)
        if pol == 1:
            phi = 2.0 * np.pi - phi
        tt = (cycles[:, None, None] * 2.0 * np.pi + phi[None] - ph) / w  # (Cy, M, K)
        sel = np.broadcast_to(ok[None], tt.shape)
        out_t.append(tt[sel])
        out_pix.append(np.broadcast_to(maps.lamp_pix[None, :, None], sel.shape)[sel])
        out_pol.append(np.full(int(sel.sum()), pol, dtype=np.uint8))
    t, pix, pol = np.concatenate(out_t), np.concatenate(out_pix), np.concatenate(out_pol)
    keep = (t >= t0) & (t < t1)
    t, pix, pol = t[keep], pix[keep], pol[keep]
    t = _burst_times(t, pix, None, pol == 0, maps, physics, rng)
    return t, pix, pol, np.full(len(t), SRC_LAMP, dtype=np.int64)


# ---------------------------------------------------------------------------------------------
# Refractory period and the chunked stream


def apply_refractory(t: np.ndarray, pix: np.ndarray, last_t: np.ndarray, refractory_s: float) -> np.ndarray:
    """Delay events so that each pixel's events are at least ``refractory_s`` apart.

    ``t_i' = max(t_i, t_{i-1}' + r)`` per pixel in time order, starting from ``last_t[pix]``
    (the pixel's last emitted event, -inf if none). Returns new times, same order as ``t``.
    """
    if len(t) == 0 or refractory_s <= 0:
        return np.maximum(t, last_t[pix] + refractory_s) if len(t) else t
    order = np.lexsort((t, pix))
    ts, ps = t[order], pix[order]
    ts = np.maximum(ts, last_t[ps] + refractory_s)
    start = np.empty(len(ps), dtype=bool)
    start[0] = True
    start[1:] = ps[1:] != ps[:-1]
    gid = np.cumsum(start) - 1
    rank = np.arange(len(ts)) - np.flatnonzero(start)[gid]
    s = ts - rank * refractory_s
    lo = s.min()
    big = (s.max() - lo) + 1.0
    cm = np.maximum.accumulate((s - lo) + gid * big) - gid * big + lo  # per-pixel running max
    out = np.empty_like(t)
    out[order] = cm + rank * refractory_s
    return out


@njit(cache=True)
def _refractory_in_time_order(t, pix, order, last_t, refractory_s):
    out = np.empty_like(t)
    last = last_t.copy()
    for i in order:
        p = pix[i]
        v = max(t[i], last[p] + refractory_s)
        out[i] = v
        last[p] = v
    return out


def apply_refractory_compiled(t: np.ndarray, pix: np.ndarray, last_t: np.ndarray, refractory_s: float) -> np.ndarray:
    """:func:`apply_refractory` by one compiled pass over the events in time order (the same delays:
    per pixel ``t_i' = max(t_i, t_{i-1}' + r)``; rounding may differ in the last bit): for the
    textured ground's millions of events per chunk, where the lexsort dominates."""
    if len(t) == 0:
        return t
    order = np.argsort(t, kind="stable")
    return _refractory_in_time_order(t, pix.astype(np.int64), order, last_t, float(refractory_s))


@dataclass
class EventChunk:
    """One chunk of the stream: time-sorted events and the source of each."""

    t0: float
    t1: float
    events: np.ndarray  # EVENT_DTYPE (n,)
    source: np.ndarray  # int64 (n,): landmark id, SRC_NOISE, SRC_HOT, SRC_LAMP or SRC_TEXTURE


class EventStream:
    """Generates the event stream chunk by chunk, deterministically from the seed.

    Args:
        occlusions: ``(landmark_id, t_start_s, t_end_s)`` intervals with no light from that LED.
        texture: the calibrated ground texture (:mod:`sim.texture`), or None for none. With one,
            chunks are shortened to bound the texture events per chunk (:meth:`GroundTexture.chunk_s`)
            and the texture's events join the others before the refractory period and the sort.
    """

    def __init__(
        self,
        traj: Trajectory,
        rig: Rig,
        physics: Physics,
        leds: LedSet,
        maps: SensorMaps,
        occlusions: tuple[tuple[int, float, float], ...],
        seed: int,
        texture=None,
    ):
        self.traj, self.rig, self.physics, self.leds, self.maps = traj, rig, physics, leds, maps
        self.occlusions = occlusions if physics.occlusions else ()
        self.seed = seed
        self.texture = texture

    def occluded(self, led_i: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(E,) bool: LED (by index into the rig) hidden at time t."""
        hidden = np.zeros(len(t), dtype=bool)
        for lid, a, b in self.occlusions:
            hidden |= (self.leds.ids[led_i] == lid) & (t >= a) & (t < b)
        return hidden

    def chunks(self, duration_s: float, chunk_s: float) -> Iterator[EventChunk]:
        """Yield time-ordered chunks covering [0, duration_s)."""
        W, H = self.maps.width, self.maps.height
        last_t = np.full(W * H, -np.inf)
        carry = (np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.uint8), np.zeros(0, np.int64))
        tex_state = None
        if self.texture is not None:
            from .texture import TextureState

            chunk_s = self.texture.chunk_s(chunk_s)
            tex_state = TextureState(self.texture, self.maps.threshold, self.seed, self.traj)
        n_chunks = max(int(np.ceil(duration_s / chunk_s - 1e-9)), 1)
        ph = self.physics
        for ci in range(n_chunks):
            t0 = ci * chunk_s
            t1 = min((ci + 1) * chunk_s, duration_s)
            # one generator per source and chunk: switching a source off leaves the others' draws
            rng = [np.random.default_rng([self.seed, _STREAM_CHUNK, ci, k]) for k in range(5)]
            edges = led_edges(self.leds, ph, t0, t1, rng[0])
            keep = ~self.occluded(edges[0], edges[1])
            edges = tuple(e[keep] for e in edges)
            parts = [
                carry,
                led_spot_events(self.traj, self.rig, self.leds, self.maps, ph, edges, rng[1]),
                background_events(self.maps, t0, t1, rng[2]),
                hot_pixel_events(self.maps, t0, t1, rng[3]),
                lamp_events(self.maps, ph, t0, t1, rng[4]),
            ]
            if tex_state is not None:
                parts.append(self._texture_events(tex_state, t1, ci == n_chunks - 1, ci))
            t, pix, pol, src = (np.concatenate([p[i] for p in parts]) for i in range(4))
            if tex_state is None:
                t = apply_refractory(t, pix, last_t, ph.refractory_s)
            else:
                t = apply_refractory_compiled(t, pix, last_t, ph.refractory_s)
            order = np.argsort(t, kind="stable")
            t, pix, pol, src = t[order], pix[order], pol[order], src[order]
            cut = int(np.searchsorted(t, t1, side="left"))
            last = ci == n_chunks - 1
            carry = (t[cut:], pix[cut:], pol[cut:], src[cut:]) if not last else carry
            t, pix, pol, src = t[:cut], pix[:cut], pol[:cut], src[:cut]
            np.maximum.at(last_t, pix, t)
            ev = np.empty(len(t), dtype=EVENT_DTYPE)
            ev["t"], ev["x"], ev["y"], ev["p"] = t, pix % W, pix // W, pol
            yield EventChunk(t0, t1, ev, src)

    def _texture_events(self, state, t1: float, last: bool, ci: int):
        """The ground texture's events up to t1 (:mod:`sim.texture`): crossings outside the lit LED
        spots, with the pixels' latency and jitter; (t, pix, pol, src) unsorted."""
        from .texture import STEP_S, led_spot_mask

        t0 = state.k_done * STEP_S
        t, pix, pol = state.events(self.traj, t1, last)
        if len(t):
            ts = np.arange(t0, t1 + 0.5 * STEP_S, STEP_S)
            P = self.leds.positions_L
            p_C = camera_points(self.traj, self.rig, ts, P)  # (S, N, 3)
            u, v, _, _, front = project(self.rig, p_C)
            rng_m = np.linalg.norm(p_C, axis=-1)
            radius = 3.5 * (self.physics.psf_sigma_px + self.physics.defocus_px_m / rng_m) + 0.5
            lit = front & in_sensor(self.rig, u, v, margin_px=_MAX_SPOT_RADIUS)
            for j in range(len(P)):
                lit[:, j] &= ~self.occluded(np.full(len(ts), j), ts)
            keep = ~led_spot_mask(t, pix, self.maps.width, ts, np.nan_to_num(u), np.nan_to_num(v), radius, lit)
            t, pix, pol = t[keep], pix[keep], pol[keep]
        rng = np.random.default_rng([self.seed, _STREAM_CHUNK, ci, 5])
        t = _burst_times(t, pix, None, pol == 0, self.maps, self.physics, rng)
        return t, pix, pol, np.full(len(t), SRC_TEXTURE, dtype=np.int64)
