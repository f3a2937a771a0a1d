"""The simulated event stream against the truth: positions, frequencies, timing, switches, views."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nvbm.sim.eventcam import SRC_HOT, SRC_LAMP, SRC_NOISE, apply_refractory
from nvbm.sim.generate import simulate
from nvbm.sim.physics import Physics
from nvbm.sim.scenarios import get_scenario


@pytest.fixture(scope="module")
def ground_hover():
    """paper-hover, default physics, the first second: idle on the ground (only vibration moves)."""
    res = simulate("paper-hover", seed=3, duration_s=1.0)
    ev, src = res.all_events()
    return res, ev, src


def _pix(ev, width):
    return ev["y"].astype(np.int64) * width + ev["x"].astype(np.int64)


def _run_starts(ev, width):
    """First event of every same-polarity run, per pixel: (pix, t, p) sorted by pixel then time."""
    pix = _pix(ev, width)
    order = np.lexsort((ev["t"], pix))
    pix, t, p = pix[order], ev["t"][order], ev["p"][order].astype(np.int64)
    start = np.ones(len(t), dtype=bool)
    start[1:] = (p[1:] != p[:-1]) | (pix[1:] != pix[:-1])
    return pix[start], t[start], p[start]


def _pixel_transitions(ev, width, pixels):
    """Per pixel in ``pixels``: median OFF->ON run-start delay and median ON->ON run-start period."""
    pix, t, p = _run_starts(ev, width)
    offon, onon = [], []
    for q in pixels:
        m = pix == q
        tt, pp = t[m], p[m]
        i = np.flatnonzero((pp[:-1] == 0) & (pp[1:] == 1))
        on = tt[pp == 1]
        if len(i) >= 20 and len(on) >= 20:
            offon.append(np.median(tt[i + 1] - tt[i]))
            onon.append(np.median(np.diff(on)))
    return np.array(offon), np.array(onon)


def _visible_ids(res) -> list[int]:
    """The landmarks whose projection is in view at some time of the run, in rig order (not empty)."""
    vis = res.truth.visible.any(axis=0)
    ids = [int(i) for i, v in zip(res.truth.landmark_ids, vis) if v]
    assert ids, "no landmark in view: the loop would check nothing"
    return ids


def _central_pixels(res, lid, t_window, radius=1.0):
    """Pixels within ``radius`` px of the LED's mean true projection over the window."""
    tt = np.linspace(*t_window, 200)
    u, v = res.truth.at(tt, lid)
    if not np.all(np.isfinite(u)):
        return []
    cu, cv = u.mean(), v.mean()
    xs = np.arange(int(cu) - 2, int(cu) + 3)
    ys = np.arange(int(cv) - 2, int(cv) + 3)
    X, Y = np.meshgrid(xs, ys)
    near = (X - cu) ** 2 + (Y - cv) ** 2 <= radius**2
    return list((Y[near] * res.rig.camera.width + X[near]).ravel())


def test_stream_is_time_ordered_and_well_formed(ground_hover):
    res, ev, src = ground_hover
    assert np.all(np.diff(ev["t"]) >= 0.0)
    assert ev["t"].min() >= 0.0 and ev["t"].max() < 1.0
    assert ev["x"].max() < 640 and ev["y"].max() < 480 and set(np.unique(ev["p"])) == {0, 1}
    # realistic totals: LEDs plus ~60 kev/s background, a lamp and hot pixels
    assert 2e5 < len(ev) < 2e6
    for s in (SRC_NOISE, SRC_HOT, SRC_LAMP):
        assert np.count_nonzero(src == s) > 1000
    assert 4e4 < np.count_nonzero(src == SRC_NOISE) < 9e4  # 0.2 Hz/px x 307200 px x 1 s


def test_refractory_holds_everywhere(ground_hover):
    res, ev, _ = ground_hover
    pix = _pix(ev, 640)
    order = np.lexsort((ev["t"], pix))
    dt = np.diff(ev["t"][order])
    same = pix[order][1:] == pix[order][:-1]
    assert dt[same].min() >= res.scenario.physics.refractory_s - 1e-12


def test_apply_refractory_delays_not_drops():
    t = np.array([0.0, 1e-6, 2e-6, 1.0, 5e-6])
    pix = np.array([3, 3, 3, 3, 4])
    last = np.full(10, -np.inf)
    last[4] = 0.0
    out = apply_refractory(t, pix, last, 1e-5)
    assert np.allclose(out, [0.0, 1e-5, 2e-5, 1.0, 1e-5])
    assert np.array_equal(t, [0.0, 1e-6, 2e-6, 1.0, 5e-6])  # input untouched


def test_led_events_sit_on_the_true_projections(ground_hover):
    res, ev, src = ground_hover
    seen = 0
    for lid in res.rig.landmark_ids:
        m = src == lid
        if np.count_nonzero(m) < 1000:
            continue
        seen += 1
        u, v = res.truth.at(ev["t"][m], lid)
        du, dv = ev["x"][m] - u, ev["y"][m] - v
        # centroid bias well under a pixel; individual events spread over the spot (sigma ~1.2 px
        # plus the +-1.3 px vibration wobble)
        assert np.hypot(du.mean(), dv.mean()) < 0.25, lid
        assert np.median(np.hypot(du, dv)) < 2.5, lid
        assert np.hypot(du, dv).max() < 8.0, lid
    # on the ground at (-5, 0, 0.15) the three top LEDs (z 1.8-2.2 m) are above the view
    assert seen == 4
    assert not res.truth.visible[:, 2:5].any() and res.truth.visible[:, [0, 1, 5, 6]].all()


def test_run_start_transition_frequencies_match_the_rig():
    """OFF->ON (first event of an OFF run to the first of the next ON run, f = 1/(2 dt)) and
    ON->ON whole periods, median over the central pixels of each LED, with the ON/OFF latency
    asymmetry off: within 1 % of the rig's frequency."""
    scn = get_scenario("paper-hover").with_physics(latency_off_extra_s=0.0)
    res = simulate(scn, seed=5, duration_s=1.0)
    ev, _ = res.all_events()
    checked = 0
    for lm in res.rig.landmarks:
        px = _central_pixels(res, lm.id, (0.0, 1.0))
        if not px:
            continue
        offon, onon = _pixel_transitions(ev, 640, px)
        assert len(offon) >= 1, lm.id
        f_offon = 1.0 / (2.0 * np.median(offon))
        f_onon = 1.0 / np.median(onon)
        assert f_offon == pytest.approx(lm.frequency_hz, rel=0.01), lm.id
        assert f_onon == pytest.approx(lm.frequency_hz, rel=0.01), lm.id
        checked += 1
    assert checked == 4


def test_off_latency_biases_off_to_on_by_the_configured_amount(ground_hover):
    """Default physics: OFF events 50 us slower, so OFF->ON run-start delays are T/2 - ~50 us
    (the bias the front end faces), while whole ON->ON periods stay unbiased."""
    res, ev, _ = ground_hover
    extra = res.scenario.physics.latency_off_extra_s
    checked = []
    for lm in res.rig.landmarks:
        px = _central_pixels(res, lm.id, (0.0, 1.0))
        if not px:
            continue
        offon, onon = _pixel_transitions(ev, 640, px)
        bias = np.median(offon) - 0.5 / lm.frequency_hz
        assert bias == pytest.approx(-extra, abs=20e-6), lm.id
        assert 1.0 / np.median(onon) == pytest.approx(lm.frequency_hz, rel=0.01), lm.id
        checked.append(lm.id)
    assert checked == _visible_ids(res)  # the four LEDs in view on the ground, each checked


def test_burst_timing_after_each_edge(ground_hover):
    """Bursts follow their edge after ~100-300 us, OFF 50 us later than ON, events tens of us apart."""
    res, ev, src = ground_hover
    leds = res.leds
    checked = []
    for i, lid in enumerate(leds.ids):
        m = src == lid
        if not m.any():
            continue
        t, p = ev["t"][m], ev["p"][m]
        f, ph = leds.freq_hz[i], leds.phase[i]
        cyc = np.where(p == 1, t * f - ph, t * f - ph - leds.duty)
        since = ((cyc + 0.01) % 1.0 - 0.01) / f  # time since the nominal edge (edges jitter 2 us)
        first_on = np.median(since[p == 1])
        first_off = np.median(since[p == 0])
        assert 80e-6 < first_on < 400e-6, lid
        assert first_off - first_on == pytest.approx(50e-6, abs=20e-6), lid
        assert since.min() > 15e-6 and since.max() < 0.5 / f  # every event follows its own edge
        checked.append(int(lid))
    assert checked == _visible_ids(res)  # every LED in view fired and was checked
    # within a burst (same pixel, same polarity, consecutive) events are tens of microseconds apart
    led = src > 0
    pix = _pix(ev[led], 640)
    order = np.lexsort((ev["t"][led], pix))
    t, p, q = ev["t"][led][order], ev["p"][led][order], pix[order]
    dt = np.diff(t)
    in_burst = (q[1:] == q[:-1]) & (p[1:] == p[:-1]) & (dt < 0.5e-3)
    assert 20e-6 < np.median(dt[in_burst]) < 100e-6


def test_ideal_physics_fires_exactly_at_the_edges():
    scn = replace(get_scenario("paper-hover"), physics=Physics.ideal())
    res = simulate(scn, seed=1, duration_s=0.3)
    ev, src = res.all_events()
    assert np.all(src > 0)  # LED events only
    leds = res.leds
    checked = []
    for i, lid in enumerate(leds.ids):
        m = src == lid
        if not m.any():
            continue
        t, p = ev["t"][m], ev["p"][m]
        f, ph = leds.freq_hz[i], leds.phase[i]
        cyc = np.where(p == 1, t * f - ph, t * f - ph - leds.duty)
        assert np.abs(cyc - np.rint(cyc)).max() < 1e-9
        assert f == res.rig.landmark(lid).frequency_hz  # no frequency error in ideal physics
        checked.append(int(lid))
    assert checked == _visible_ids(res)  # every LED in view fired and was checked


def test_same_seed_same_stream_different_seed_different():
    a = simulate("paper-square", seed=7, duration_s=0.6)
    b = simulate("paper-square", seed=7, duration_s=0.6)
    c = simulate("paper-square", seed=8, duration_s=0.6)
    ea, sa = a.all_events()
    eb, sb = b.all_events()
    ec, _ = c.all_events()
    assert np.array_equal(ea, eb) and np.array_equal(sa, sb)
    assert np.array_equal(a.imu, b.imu) and np.array_equal(a.groundtruth, b.groundtruth)
    assert np.array_equal(ea, a.all_events()[0])  # regenerating the chunks gives the same stream
    assert len(ea) != len(ec) or not np.array_equal(ea, ec)
    assert not np.array_equal(a.imu, c.imu)
    assert not np.array_equal(a.groundtruth, c.groundtruth)  # vibration and wander phases differ


def test_switching_background_off_leaves_only_led_spots():
    scn = get_scenario("paper-hover").with_physics(background_rate_hz=0.0, hot_pixels=0, lamp=False)
    res = simulate(scn, seed=2, duration_s=0.5)
    ev, src = res.all_events()
    assert np.all(src > 0)
    # label-free: every event lies within 6 px of a visible LED's true projection
    tt = ev["t"]
    d = np.full(len(ev), np.inf)
    for lid in res.rig.landmark_ids:
        u, v = res.truth.at(tt, lid)
        d = np.fmin(d, np.hypot(ev["x"] - u, ev["y"] - v))
    assert d.max() < 6.0
    on = simulate("paper-hover", seed=2, duration_s=0.5)
    ev_on, src_on = on.all_events()
    assert np.count_nonzero(src_on < 0) > 20000


def test_lamp_flickers_at_twice_mains_in_its_blob():
    scn = replace(get_scenario("paper-hover"), physics=replace(Physics.ideal(), lamp=True), rig=get_scenario("paper-hover").rig)
    scn = replace(scn, led_intensity_mcd=1e-9)  # no LED light
    res = simulate(scn, seed=0, duration_s=0.5)
    ev, src = res.all_events()
    assert np.all(src == SRC_LAMP)
    cu, cv = scn.physics.lamp_center_px
    assert np.hypot(ev["x"] - cu, ev["y"] - cv).max() <= scn.physics.lamp_radius_px
    px = [int(cv) * 640 + int(cu)]
    offon, onon = _pixel_transitions(ev, 640, px)
    assert 1.0 / np.median(onon) == pytest.approx(2 * scn.physics.mains_hz, rel=0.01)
    assert 90.0 < 1.0 / (2.0 * np.median(offon)) < 150.0  # below the rig's 200 Hz floor


def test_occluded_and_out_of_view_landmarks_fire_nothing():
    res = simulate("tiny", seed=0)
    ev, src = res.all_events()
    truth = res.truth
    margin_px = 6.0
    cam = res.rig.camera
    went_out = 0
    for j, lid in enumerate(res.rig.landmark_ids):
        u, v, vis = truth.u[:, j], truth.v[:, j], truth.visible[:, j]  # truth at 1 kHz
        with np.errstate(invalid="ignore"):
            far_out = ~np.isfinite(u) | (u < -margin_px) | (u > cam.width + margin_px) | (v < -margin_px) | (v > cam.height + margin_px)
        hidden = far_out | _occluded(res, lid, truth.t)
        assert not np.any(vis & hidden)
        # allow 1 ms for latency around visibility changes
        k = np.clip(np.searchsorted(truth.t, ev["t"][src == lid] - 1e-3), 0, len(truth.t) - 1)
        assert not np.any(hidden[k] & hidden[np.clip(k - 1, 0, None)]), lid
        went_out += int(far_out.any())
    assert went_out >= 1  # the yaw swing takes a landmark out of the view
    lid, a, b = res.scenario.occlusions[0]
    occ = (src == lid) & (ev["t"] > a + 1e-3) & (ev["t"] < b)
    assert not occ.any()
    assert np.any((src == lid) & (ev["t"] < a)) and np.any((src == lid) & (ev["t"] > b))
    j = int(np.flatnonzero(res.rig.landmark_ids == lid)[0])
    in_occ = (truth.t >= a) & (truth.t < b)
    assert not truth.visible[in_occ, j].any()


def _occluded(res, lid, t):
    hid = np.zeros(len(t), dtype=bool)
    for l2, a, b in res.scenario.occlusions:
        if l2 == lid:
            hid |= (t >= a) & (t < b)
    return hid
