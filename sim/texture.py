"""A textured ground under the rover, seen by the moving camera: the events of the scene's background.

The ground is the plane ``z = 0`` of L (the rover's frame; on a slope, ``Physics.rover_tilt_deg``,
the slope itself). Its log radiance is procedural and seeded: multi-octave value noise (wavelengths
0.5 m down to 8 mm, amplitude ``0.6^k`` at octave k, read from one seeded periodic 256 x 256 lattice
at a random offset per octave)
times a slowly varying local contrast ``~exp(0.8 n_c)`` (a cubic) (``n_c`` value noise of 3 m wavelength): blobs
of every size and patches of rough and smooth ground. ``contrast`` scales the whole log radiance;
the generator sets it (:func:`calibrate`) so that the mean texture event rate over the run meets
``Physics.texture_rate_mevs``.

Each pixel's log intensity is the texture's log radiance where its ray (the rig's lens, undistorted)
meets the ground, area-averaged over the pixel's footprint: octave k is attenuated by
``~exp(-2 (w / lambda_k)^2)`` with ``w = range / (f cos(incidence))`` the footprint's long axis, so
the far, grazing ground blurs out instead of aliasing (and the horizon and the sky, where no ray
meets the ground, are flat). The pixel follows the DVS reference model: an event each time its log
intensity moves by its contrast threshold ``C`` (:class:`sim.eventcam.SensorMaps`' per-pixel
thresholds) from its reference, which then moves by ``C``; ON up, OFF down. The log intensity is
sampled every :data:`STEP_S` along the true trajectory (``T_LB`` with its vibration) and each
crossing is dated by linear interpolation between samples; the events then get the LEDs' per-pixel
latency, OFF delay and jitter (:func:`sim.eventcam._burst_times`) and share the refractory period.
The reference starts at ``L - u C`` (``u`` uniform in (-1, 1) per pixel, inside the dead band
``|L - ref| < C``) :data:`WARMUP_S` before t = 0, whose events are discarded, so the references are
in their steady state when the recording starts; a still camera fires nothing.

Occlusion: the LEDs are in front of the ground. A texture event within an LED's spot (3.5 PSF sigma
+ 0.5 px of its projection, while the LED is in view and not occluded) is dropped: those pixels' events are the LED's.
The rover's body is not drawn (the ground shows through it), and a driving rover carries its ground
with it (L moves; only the UAV's motion relative to the rover makes texture events).

Speed: the kernel is compiled (numba), one pass per pixel over the chunk's samples, octaves finer
than the footprint skipped; chunks are shortened so that one holds ~:data:`EVENTS_PER_CHUNK` texture
events, which bounds the memory at any rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from nvbm.messages.camera import undistort_normalized
from nvbm.messages.rig import Rig

from .errors import SimError

#: Time between two samples of the pixels' log intensity, seconds (~1 px of the fastest vibration).
STEP_S = 1e-3
#: The pixels' warm-up before t = 0 (and before each calibration window), seconds.
WARMUP_S = 0.05
#: Texture events a chunk is sized for (memory bound).
EVENTS_PER_CHUNK = 1_500_000

_OCTAVES = 7
_LAMBDA0_M = 0.5
_PERSISTENCE = 0.6
_CMAP_LAMBDA_M = 3.0
_CMAP_GAIN = 0.8
_AA_CUT = 1.9  # octaves with footprint > 1.9 lambda (weight < 1e-3) are skipped
_STREAM_TEXTURE = 320
_LATTICE = 256  # lattice cells per side: the finest octave repeats every 2 m, the coarsest every 128 m

# calibration: pilot windows and pixel subsampling
_PILOT_WINDOWS = 12
_PILOT_WINDOW_S = 0.025
_PILOT_PIXELS = 25_000
_CAL_ITER = 12
_CAL_TOL = 0.01
_MAX_CONTRAST = 50.0


@dataclass(frozen=True)
class GroundTexture:
    """A seeded ground texture and the camera's pixel rays (see the module docstring).

    Attributes:
        contrast: log-radiance scale (0 = flat ground); set by :func:`calibrate`.
        target_mevs, pilot_mevs: the rate asked for and the calibration's estimate at ``contrast``.
    """

    lattice: np.ndarray  # (N, N) float32 lattice values in [-1, 1], periodic, shared by the octaves
    offsets: np.ndarray  # (K + 1, 2) each octave's (then the contrast map's) offset into it, cells
    inv_lambda: np.ndarray  # (K + 1,) 1 / wavelength per octave, then the contrast map's, 1/m
    weights: np.ndarray  # (K,) amplitude per octave
    rays_C: np.ndarray  # (H*W, 3) undistorted ray direction per pixel, camera frame (z = 1)
    R_CB: np.ndarray
    c_B: np.ndarray  # camera centre in B
    inv_f: float  # 1 / focal length, 1/px
    contrast: float = 1.0
    target_mevs: float = 0.0
    pilot_mevs: float = float("nan")

    def chunk_s(self, chunk_s: float) -> float:
        """The chunk length that keeps a chunk near :data:`EVENTS_PER_CHUNK` texture events."""
        rate = max(self.target_mevs, 1e-6) * 1e6
        c = min(chunk_s, max(EVENTS_PER_CHUNK / rate, 0.02))
        return max(round(c / STEP_S), 1) * STEP_S


def make_texture(rig: Rig, seed: int) -> GroundTexture:
    """The seed's texture (contrast 1) for the rig's camera."""
    rng = np.random.default_rng([seed, _STREAM_TEXTURE])
    c = rig.camera
    yy, xx = np.mgrid[0 : c.height, 0 : c.width]
    xy_d = np.stack([(xx.ravel() - c.cx) / c.fx, (yy.ravel() - c.cy) / c.fy], axis=1)
    xy = undistort_normalized(xy_d, c.dist) if c.has_distortion else xy_d
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    ci = rig.camera_imu
    k = np.arange(_OCTAVES)
    return GroundTexture(
        lattice=rng.uniform(-1.0, 1.0, size=(_LATTICE, _LATTICE)).astype(np.float32),
        offsets=rng.uniform(0.0, _LATTICE, size=(_OCTAVES + 1, 2)),
        inv_lambda=np.append(1.0 / (_LAMBDA0_M * 0.5**k), 1.0 / _CMAP_LAMBDA_M),
        weights=_PERSISTENCE**k,
        rays_C=np.ascontiguousarray(rays),
        R_CB=np.asarray(ci.R_CB, dtype=np.float64),
        c_B=-np.asarray(ci.R_CB, dtype=np.float64).T @ np.asarray(ci.t_CB, dtype=np.float64),
        inv_f=1.0 / float(np.sqrt(c.fx * c.fy)),
    )


def _poses(traj, tex: GroundTexture, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S, 3, 3) camera-ray-to-L rotations and (S, 3) camera centres in L at times t."""
    R = traj.rotation(t)
    p = traj.position(t)
    M = np.ascontiguousarray(R @ tex.R_CB.T)
    O = np.ascontiguousarray(p + R @ tex.c_B)
    return M, O


# ---------------------------------------------------------------------------------------------
# Compiled kernels


@njit(cache=True, inline="always")
def _value_noise(x, y, tab):
    """Smooth value noise of unit lattice spacing from the periodic lattice ``tab`` (N x N, N a power of 2)."""
    m = tab.shape[0] - 1
    fx = math.floor(x)
    fy = math.floor(y)
    ix = np.int64(fx) & m
    iy = np.int64(fy) & m
    jx = (ix + 1) & m
    jy = (iy + 1) & m
    tx = x - fx
    ty = y - fy
    tx = tx * tx * (3.0 - 2.0 * tx)
    ty = ty * ty * (3.0 - 2.0 * ty)
    a = tab[iy, ix]
    b = tab[iy, jx]
    c = tab[jy, ix]
    d = tab[jy, jx]
    ab = a + (b - a) * tx
    return ab + ((c + (d - c) * tx) - ab) * ty


@njit(cache=True, inline="always")
def _gauss_att(q):
    """~exp(-2 q^2) (the 2nd-order Pade-like 1 / (1 + x + x^2 / 2), x = 2 q^2): the footprint's attenuation."""
    x = 2.0 * q * q
    return 1.0 / (1.0 + x * (1.0 + 0.5 * x))


@njit(cache=True, inline="always")
def _log_radiance(rx, ry, rz, M, O, s, tab, offs, inv_lam, wgt, inv_f):
    """Unit-contrast log radiance seen along ray (rx, ry, rz) (camera frame) at sample s."""
    dz = M[s, 2, 0] * rx + M[s, 2, 1] * ry + M[s, 2, 2] * rz
    oz = O[s, 2]
    if oz <= 0.0 or dz >= 0.0:
        return 0.0
    dx = M[s, 0, 0] * rx + M[s, 0, 1] * ry + M[s, 0, 2] * rz
    dy = M[s, 1, 0] * rx + M[s, 1, 1] * ry + M[s, 1, 2] * rz
    lam = -oz / dz
    gx = O[s, 0] + lam * dx
    gy = O[s, 1] + lam * dy
    n2 = dx * dx + dy * dy + dz * dz
    w = lam * n2 * inv_f / (-dz)  # footprint's long axis, metres: range / (f cos(incidence))
    K = wgt.shape[0]
    # the contrast map's wavelength is the coarsest: if it is blurred out, so is everything
    qc = w * inv_lam[K]
    if qc > _AA_CUT:
        return 0.0
    acc = 0.0
    q = w * inv_lam[0]
    att = _gauss_att(q)  # octave k: att0 ** (4 ** k), the same filter at each octave's scale
    for k in range(K):
        if q > _AA_CUT:
            break
        acc += wgt[k] * att * _value_noise(gx * inv_lam[k] + offs[k, 0], gy * inv_lam[k] + offs[k, 1], tab)
        q *= 2.0
        att *= att
        att *= att
    x = _CMAP_GAIN * _value_noise(gx * inv_lam[K] + offs[K, 0], gy * inv_lam[K] + offs[K, 1], tab) * _gauss_att(qc)
    return acc * (1.0 + x * (1.0 + x * (0.5 + x * (1.0 / 6.0))))  # ~exp(x), x in [-0.8, 0.8]


@njit(cache=True)
def _pixel_pass(rays, pix, thr, u0, M, O, ts, t_prev, ref, lprev, init, contrast,
                tab, offs, inv_lam, wgt, inv_f, count_only, out_t, out_pix, out_pol):
    """Advance the pixels ``pix`` over samples ``ts`` (the one before at ``t_prev``); events into out_*.

    ``init[q]``: pixel q starts at ts[0] (its reference ``L - u0 C``, no events at that sample).
    Returns the number of events (out_* hold the first ``len(out_t)`` of them if more).
    """
    n = 0
    cap = out_t.shape[0]
    S = ts.shape[0]
    for q in range(pix.shape[0]):
        p = pix[q]
        rx = rays[p, 0]
        ry = rays[p, 1]
        rz = rays[p, 2]
        C = thr[q]
        r = ref[q]
        lp = lprev[q]
        s0 = 0
        if init[q]:
            lp = contrast * _log_radiance(rx, ry, rz, M, O, 0, tab, offs, inv_lam, wgt, inv_f)
            r = lp - u0[q] * C
            init[q] = False
            s0 = 1
        for s in range(s0, S):
            L = contrast * _log_radiance(rx, ry, rz, M, O, s, tab, offs, inv_lam, wgt, inv_f)
            if L - r >= C or r - L >= C:
                tp = t_prev if s == 0 else ts[s - 1]
                dt = ts[s] - tp
                dL = L - lp
                while L - r >= C:
                    r += C
                    if not count_only and n < cap:
                        f = (r - lp) / dL
                        f = min(max(f, 0.0), 1.0)
                        out_t[n] = tp + f * dt
                        out_pix[n] = p
                        out_pol[n] = 1
                    n += 1
                while r - L >= C:
                    r -= C
                    if not count_only and n < cap:
                        f = (r - lp) / dL
                        f = min(max(f, 0.0), 1.0)
                        out_t[n] = tp + f * dt
                        out_pix[n] = p
                        out_pol[n] = 0
                    n += 1
            lp = L
        ref[q] = r
        lprev[q] = lp
    return n


@njit(cache=True)
def _led_mask(t, pix, W, ts, lu, lv, lr, lvis):
    """(n,) bool: event i lies in a lit LED's spot at its time's sample (nearest of ts)."""
    n = t.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    S = ts.shape[0]
    if S == 0:
        return out
    t0 = ts[0]
    dt = (ts[-1] - t0) / (S - 1) if S > 1 else 1.0
    N = lu.shape[1]
    for i in range(n):
        s = int(math.floor((t[i] - t0) / dt + 0.5))
        s = min(max(s, 0), S - 1)
        x = pix[i] % W
        y = pix[i] // W
        for j in range(N):
            if lvis[s, j]:
                du = x - lu[s, j]
                dv = y - lv[s, j]
                if du * du + dv * dv <= lr[s, j] * lr[s, j]:
                    out[i] = True
                    break
    return out


# ---------------------------------------------------------------------------------------------
# The per-run state and the chunk generator


class TextureState:
    """Every pixel's reference and last log intensity, carried from chunk to chunk.

    The pixels start ``WARMUP_S`` before t = 0 (the camera was running before the recording) and
    their events of that warm-up are discarded: at t = 0 each reference has followed the signal for
    a while, as it has in every later chunk (a fresh reference sits closer to its next crossing)."""

    def __init__(self, tex: GroundTexture, thresholds: np.ndarray, seed: int, traj):
        n = tex.rays_C.shape[0]
        self.tex = tex
        self.pix = np.arange(n, dtype=np.int64)
        self.thr = np.ascontiguousarray(thresholds, dtype=np.float64)
        self.u0 = np.random.default_rng([seed, _STREAM_TEXTURE, 1]).uniform(-1.0, 1.0, n)
        self.ref = np.zeros(n)
        self.lprev = np.zeros(n)
        init = np.ones(n, dtype=np.bool_)
        n_warm = int(round(WARMUP_S / STEP_S))
        ts = np.arange(-n_warm, 1) * STEP_S
        M, O = _poses(traj, tex, ts)
        e = np.empty(0)
        _pixel_pass(tex.rays_C, self.pix, self.thr, self.u0, M, O, ts, ts[0], self.ref, self.lprev, init,
                    tex.contrast, tex.lattice, tex.offsets, tex.inv_lambda, tex.weights, tex.inv_f, True,
                    e, np.empty(0, np.int64), np.empty(0, np.uint8))
        self.k_done = 0  # samples k * STEP_S done (k <= k_done)

    def events(self, traj, t1: float, last: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Crossings after the last sample done up to the sample at ``t1`` (the one at or after the run's
        end when ``last``): (t, pix, pol) unsorted."""
        k1 = int(math.floor(t1 / STEP_S + 1e-9))
        if last:
            k1 = int(math.ceil(t1 / STEP_S - 1e-9))
        k0 = self.k_done
        ks = np.arange(k0 + 1, k1 + 1)
        if len(ks) == 0:
            return np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.uint8)
        ts = ks * STEP_S
        M, O = _poses(traj, self.tex, ts)
        tex = self.tex
        cap = int(tex.target_mevs * 1e6 * (ts[-1] - ts[0] + STEP_S) * 1.5) + 10_000
        saved = (self.ref.copy(), self.lprev.copy())
        init = np.zeros(len(self.pix), dtype=np.bool_)
        while True:
            out_t, out_pix, out_pol = np.empty(cap), np.empty(cap, np.int64), np.empty(cap, np.uint8)
            n = _pixel_pass(tex.rays_C, self.pix, self.thr, self.u0, M, O, ts, k0 * STEP_S, self.ref,
                            self.lprev, init, tex.contrast, tex.lattice, tex.offsets, tex.inv_lambda,
                            tex.weights, tex.inv_f, False, out_t, out_pix, out_pol)
            if n <= cap:
                break
            self.ref, self.lprev = (a.copy() for a in saved)
            cap = n
        self.k_done = k1
        return out_t[:n], out_pix[:n], out_pol[:n]


def led_spot_mask(t, pix, width, ts, lu, lv, lr, lvis) -> np.ndarray:
    """(n,) bool: the events that fall in a lit LED's spot (see the module docstring)."""
    return _led_mask(np.ascontiguousarray(t), np.ascontiguousarray(pix), int(width), np.ascontiguousarray(ts),
                     np.ascontiguousarray(lu), np.ascontiguousarray(lv), np.ascontiguousarray(lr),
                     np.ascontiguousarray(lvis))


# ---------------------------------------------------------------------------------------------
# Calibration


@njit(cache=True)
def _render(rays, pix, M, O, tab, offs, inv_lam, wgt, inv_f, out):
    """out[q, s] = unit-contrast log radiance of pixel pix[q] at sample s."""
    for q in range(pix.shape[0]):
        p = pix[q]
        for s in range(M.shape[0]):
            out[q, s] = _log_radiance(rays[p, 0], rays[p, 1], rays[p, 2], M, O, s, tab, offs, inv_lam, wgt, inv_f)


@njit(cache=True)
def _count(Lu, contrast, thr, u0, n_warm):
    """Crossings of contrast * Lu[q, :] (reference from sample 0) after sample n_warm."""
    n = 0
    for q in range(Lu.shape[0]):
        C = thr[q]
        r = contrast * Lu[q, 0] - u0[q] * C
        for s in range(1, Lu.shape[1]):
            L = contrast * Lu[q, s]
            while L - r >= C:
                r += C
                if s > n_warm:
                    n += 1
            while r - L >= C:
                r -= C
                if s > n_warm:
                    n += 1
    return n


class Pilot:
    """The calibration's sample of the run: ``_PILOT_PIXELS`` pixels drawn at random (a regular
    grid of pixels can alias with the scene and bias the estimate by 20 %) in
    ``_PILOT_WINDOWS`` windows of ``_PILOT_WINDOW_S`` spread evenly over the run, each preceded by
    :data:`WARMUP_S` whose crossings are not counted (as the stream's pixels start warm). The
    unit-contrast log radiance is rendered once; :meth:`rate_mevs` counts crossings at any contrast."""

    def __init__(self, tex: GroundTexture, traj, thresholds: np.ndarray, width: int, height: int,
                 duration_s: float, seed: int):
        rng = np.random.default_rng([seed, _STREAM_TEXTURE, 2])
        n = width * height
        pix = np.sort(rng.choice(n, size=min(_PILOT_PIXELS, n), replace=False)).astype(np.int64)
        self.scale = n / len(pix)
        self.thr = np.ascontiguousarray(thresholds[pix], dtype=np.float64)
        self.u0 = rng.uniform(-1.0, 1.0, len(pix))
        win = min(_PILOT_WINDOW_S, duration_s / _PILOT_WINDOWS)
        self.n_steps = max(int(round(win / STEP_S)), 2)
        self.n_warm = int(round(WARMUP_S / STEP_S))
        starts = (np.arange(_PILOT_WINDOWS) + 0.5) / _PILOT_WINDOWS * duration_s - 0.5 * self.n_steps * STEP_S
        starts = np.clip(starts, 0.0, max(duration_s - self.n_steps * STEP_S, 0.0))
        self.renders = []
        for t_a in starts:
            ts = t_a + np.arange(-self.n_warm, self.n_steps + 1) * STEP_S
            M, O = _poses(traj, tex, ts)
            out = np.empty((len(pix), len(ts)), dtype=np.float32)
            _render(tex.rays_C, pix, M, O, tex.lattice, tex.offsets, tex.inv_lambda, tex.weights, tex.inv_f, out)
            self.renders.append(out)
        self.seconds = len(starts) * self.n_steps * STEP_S

    def rate_mevs(self, contrast: float) -> float:
        total = sum(_count(L, float(contrast), self.thr, self.u0, self.n_warm) for L in self.renders)
        return total * self.scale / self.seconds / 1e6


def calibrate(tex: GroundTexture, traj, thresholds: np.ndarray, width: int, height: int, duration_s: float,
              target_mevs: float, seed: int) -> GroundTexture:
    """The texture with the contrast whose pilot rate (:class:`Pilot`) meets ``target_mevs``.

    Secant steps on log(rate) vs log(contrast), from contrast 1; a scene that makes too few events
    at any contrast (a still camera) ends at the largest contrast tried (``pilot_mevs`` says so)."""
    if not target_mevs > 0.0:
        raise SimError(f"texture target rate: expected > 0 Mev/s, got {target_mevs!r}")
    pilot = Pilot(tex, traj, thresholds, width, height, duration_s, seed)
    rate = pilot.rate_mevs
    c, r = 1.0, rate(1.0)
    hist = [(c, r)]
    for _ in range(_CAL_ITER):
        if r > 0 and abs(r / target_mevs - 1.0) <= _CAL_TOL:
            break
        pos = [(a, b) for a, b in hist if b > 0]
        if len(pos) >= 2:
            (c1, r1), (c2, r2) = pos[-2], pos[-1]
            slope = math.log(r2 / r1) / math.log(c2 / c1) if c2 != c1 and r2 != r1 else 1.0
            slope = min(max(slope, 0.5), 4.0)
            c_new = c2 * (target_mevs / r2) ** (1.0 / slope)
        elif len(pos) == 1:
            c_new = pos[0][0] * (target_mevs / pos[0][1])
        else:
            c_new = c * 4.0
        c_new = min(max(c_new, c / 20.0, 1e-4), c * 20.0, _MAX_CONTRAST)
        if c_new == c:
            break
        c, r = c_new, rate(c_new)
        hist.append((c, r))
    best = min(hist, key=lambda h: abs(math.log(max(h[1], 1e-12) / target_mevs)))
    return replace(tex, contrast=float(best[0]), target_mevs=float(target_mevs), pilot_mevs=float(best[1]))
