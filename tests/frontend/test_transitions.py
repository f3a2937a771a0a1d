"""TransitionDetector (paper §III-A): state across batches, burst/latency bias, jitter, f_d."""

from __future__ import annotations

import numpy as np
import pytest

from nvbm.frontend.transitions import TRANSITION_DTYPE, TransitionDetector
from frontend_synth import Led, SensorModel, led_events, noise_events, scene_events
from nvbm.messages.events import EVENT_DTYPE, make_events


def _harmonic(f):
    return 1.0 / np.mean(1.0 / f)


def _one_led(seed, freq, sensor=SensorModel(), duration=0.2, **led):
    rng = np.random.default_rng(seed)
    return led_events(rng, Led(freq, 100.3, 200.6, phase_s=1e-4, **led), 0.0, duration, sensor)


def test_batch_splits_give_the_same_transitions():
    rng = np.random.default_rng(0)
    freqs = (200.0, 350.0, 600.0, 800.0)
    leds = [Led(f, 80 + 70 * i, 60 + 50 * i, phase_s=rng.uniform(0, 0.005)) for i, f in enumerate(freqs)]
    # rims that miss edges often exercise the period-consistency check across batch boundaries
    ev = scene_events(rng, leds, 0.0, 0.12, SensorModel(miss_prob_rim=0.4), background_hz=100_000)
    whole = TransitionDetector(640, 480)(ev)
    assert whole.dtype == TRANSITION_DTYPE and whole.shape[0] > 5000
    for cuts in (np.arange(0, ev.shape[0], 211), np.sort(rng.choice(ev.shape[0], 2000, replace=False))):
        det = TransitionDetector(640, 480)
        edges = np.concatenate([[0], cuts[cuts > 0], [ev.shape[0]]])
        parts = [det(ev[a:b]) for a, b in zip(edges[:-1], edges[1:])]
        assert np.array_equal(np.concatenate(parts), whole)
    # single events, one at a time, over a short stretch
    det = TransitionDetector(640, 480)
    head = ev[:3000]
    one = np.concatenate([det(head[i : i + 1]) for i in range(head.shape[0])])
    assert np.array_equal(one, TransitionDetector(640, 480)(head))


def test_output_is_time_ordered_and_reset_forgets():
    ev = _one_led(1, 400.0)
    det = TransitionDetector(640, 480)
    tr = det(ev)
    assert np.all(np.diff(tr["t"]) >= 0)
    det.reset()
    assert np.array_equal(det(ev), tr)


@pytest.mark.parametrize("freq", [250.0, 600.0])
def test_burst_length_does_not_bias_f(freq):
    short = SensorModel(burst_min=1, burst_max=1, jitter_s=20e-6)
    long_ = SensorModel(burst_min=6, burst_max=6, jitter_s=20e-6)
    f1 = _harmonic(TransitionDetector(640, 480)(_one_led(2, freq, short))["f"])
    f6 = _harmonic(TransitionDetector(640, 480)(_one_led(2, freq, long_))["f"])
    assert abs(f1 - freq) / freq < 0.002
    assert abs(f6 - f1) / f1 < 0.005
    # the letter of eq. 2 (last OFF event -> next ON event) is what a burst biases: check the
    # generator really makes that bias, so that the test above means something
    ev = _one_led(2, freq, long_)
    lit = ev[(ev["x"] == 100) & (ev["y"] == 201)]
    on = np.flatnonzero((lit["p"][1:] == 1) & (lit["p"][:-1] == 0)) + 1
    f_literal = 0.5 / np.median(lit["t"][on] - lit["t"][on - 1])
    assert f_literal > 1.05 * freq


def test_whole_period_cancels_latency_asymmetry_half_period_does_not():
    sensor = SensorModel(latency_on_s=100e-6, latency_off_s=150e-6, jitter_s=25e-6)  # OFF 50 us late
    tr = TransitionDetector(640, 480)(_one_led(3, 600.0, sensor))
    assert abs(_harmonic(tr["f"]) - 600.0) < 0.5  # < 0.1 %
    # the half period OFF edge -> ON edge is 50 us short of T/2: f_half ~ +6 % high
    assert _harmonic(tr["f_half"]) > 1.04 * 600.0


def test_jitter_spread_and_multi_period_averaging():
    jit = 30e-6
    tr = TransitionDetector(640, 480, periods_max=4)(_one_led(4, 500.0, SensorModel(jitter_s=jit), 0.3))
    T = 1.0 / 500.0
    for k in (1, 4):
        sel = tr["periods"] == k
        assert sel.sum() > 100
        dt = k / tr["f"][sel]  # span of the k periods
        # two independently jittered ON edges bound the span: std sqrt(2) * jitter, whatever k
        assert np.std(dt - k * T) == pytest.approx(np.sqrt(2.0) * jit, rel=0.15)
        assert abs(np.mean(dt) - k * T) < 3e-6
    assert np.mean(tr["periods"] == 4) > 0.6  # most transitions come from established pixels
    one = TransitionDetector(640, 480, periods_max=1)(_one_led(4, 500.0, SensorModel(jitter_s=jit), 0.3))
    assert np.all(one["periods"] == 1)
    assert np.std(tr["f"][tr["periods"] == 4]) < 0.4 * np.std(one["f"])


def test_below_fd_not_detected_above_is():
    det = TransitionDetector(640, 480, tau_s=0.01)
    assert det(_one_led(5, 80.0, duration=0.3)).shape[0] == 0  # f < f_d = 100 Hz
    det.reset()
    tr = det(_one_led(5, 130.0, duration=0.3))
    assert tr.shape[0] > 100 and abs(_harmonic(tr["f"]) - 130.0) < 0.5


def test_missed_edges_rarely_alias_to_sub_harmonics():
    # rim pixels skip up to 30 % of edges; a period spanning missed edges must not come out as
    # f/2 or f/3 (600 / 3 = 200 Hz would alias onto another landmark)
    sensor = SensorModel(miss_prob_rim=0.3)
    tr = TransitionDetector(640, 480)(_one_led(6, 600.0, sensor, sigma_px=3.0))
    assert tr.shape[0] > 1000
    alias = np.abs(tr["f"] / 600.0 - 1.0) > 0.25
    # the ratio test and the chain-consistency test leave only the first period after a break
    # (nothing to compare with), and only rarely; multi-period estimates never alias
    assert alias.mean() < 0.002
    assert np.all(tr["periods"][alias] == 1)


def test_background_noise_makes_few_transitions():
    rng = np.random.default_rng(7)
    ev = noise_events(rng, 300_000.0, 0.0, 0.2)  # 300 k ev/s of random pixels and polarities
    tr = TransitionDetector(640, 480)(ev)
    assert tr.shape[0] < 0.001 * ev.shape[0]


def test_input_checks():
    det = TransitionDetector(64, 48)
    assert det(np.empty(0, EVENT_DTYPE)).shape == (0,)
    with pytest.raises(ValueError, match="time-ordered"):
        det(make_events([0.2, 0.1], [1, 1], [1, 1], [0, 1]))
    det(make_events([0.5], [1], [1], [1]))
    with pytest.raises(ValueError, match="time-ordered"):
        det(make_events([0.4], [1], [1], [1]))  # before the previous batch's end
    with pytest.raises(ValueError, match="outside"):
        det(make_events([0.6], [64], [1], [1]))
    for bad in (dict(tau_s=0.0), dict(run_gap_s=0.01), dict(period_ratio_tol=1.5), dict(periods_max=0)):
        with pytest.raises(ValueError):
            TransitionDetector(64, 48, **bad)
    with pytest.raises(ValueError):
        TransitionDetector(0, 48)
