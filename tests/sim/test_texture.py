"""The textured ground (sim/texture.py): its mean rate meets the target, motion makes it, it merges
sorted with the LEDs' events behind their spots, rate 0 is the stream of before, and the front end
still identifies the landmarks over it."""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace

import numpy as np
import pytest

from nvbm.cli import main
from nvbm.sim import get_scenario, run_sim, simulate
from nvbm.sim.eventcam import SRC_TEXTURE
from nvbm.sim.errors import SimError

#: (events, sha256 of events + sources) of seed 3 before the texture existed (commit 83433ea).
BEFORE = {
    ("tiny", 0.5): (146389, "7833755c4c9299f688b4efb6ee4faa04dafb85784c33cb2de670efb95578d646"),
    ("paper-square", 1.5): (715063, "8f0b703d9ba41d0732a2114c965b10445a8b7aa371baa817821ad24cefffd791"),
}


@pytest.mark.parametrize("name,duration", list(BEFORE))
def test_rate_zero_is_the_stream_of_before(name, duration):
    res = simulate(get_scenario(name).with_physics(texture_rate_mevs=0.0), seed=3, duration_s=duration)
    assert res.texture is None
    ev, src = res.all_events()
    assert (len(ev), hashlib.sha256(ev.tobytes() + src.tobytes()).hexdigest()) == BEFORE[(name, duration)]


def _check_stream(res, ev, src):
    """Time-sorted; a pixel's events (texture and LEDs alike) at least the refractory period apart."""
    assert np.all(np.diff(ev["t"]) >= 0)
    pix = ev["y"].astype(np.int64) * res.maps.width + ev["x"]
    order = np.lexsort((ev["t"], pix))
    same = pix[order][1:] == pix[order][:-1]
    gaps = np.diff(ev["t"][order])[same]
    assert gaps.min() >= res.scenario.physics.refractory_s - 1e-9


@pytest.mark.parametrize("name,rate", [("tiny", 0.5), ("tiny", 5.0),
                                       pytest.param("paper-square", 20.0, marks=pytest.mark.slow)])
def test_the_mean_texture_rate_meets_the_target(name, rate):
    """Within 20 % of the target over the run (0.3 s), on the 320 x 240 and the 640 x 480 sensor."""
    d = 0.3
    res = simulate(get_scenario(name).with_physics(texture_rate_mevs=rate), seed=1, duration_s=d)
    ev, src = res.all_events()
    got = np.count_nonzero(src == SRC_TEXTURE) / d / 1e6
    assert abs(got / rate - 1.0) <= 0.2, (got, rate, res.texture)
    assert abs(res.texture.pilot_mevs / rate - 1.0) <= 0.05  # the calibration met its own estimate
    _check_stream(res, ev, src)
    if name == "tiny":  # the LEDs' spots are theirs: no texture event within 3.5 sigma (>= 4 px) of a lit LED
        tex = src == SRC_TEXTURE
        for j, lid in enumerate(res.truth.landmark_ids):
            u = np.interp(ev["t"][tex], res.truth.t, res.truth.u[:, j])
            v = np.interp(ev["t"][tex], res.truth.t, res.truth.v[:, j])
            vis = np.interp(ev["t"][tex], res.truth.t, res.truth.visible[:, j].astype(float)) == 1.0
            dist = np.hypot(ev["x"][tex] - u, ev["y"][tex] - v)[vis]
            assert dist.size == 0 or dist.min() > 3.9


def test_texture_events_are_made_by_motion():
    """A camera idling still on the ground (no vibration, no wander) sees the texture but makes no
    texture event at any contrast; the same idle with the motors' vibration meets the target."""
    base = get_scenario("tiny")
    idle = replace(base, trajectory=replace(base.trajectory, ground_idle_s=5.0))
    still = idle.with_physics(texture_rate_mevs=2.0, vibration_deg=0.0, vibration_accel_mps2=0.0, wander=False)
    res = simulate(still, seed=0, duration_s=0.3)
    _ev, src = res.all_events()
    assert np.count_nonzero(src == SRC_TEXTURE) == 0 and res.texture.pilot_mevs == 0.0
    res = simulate(idle.with_physics(texture_rate_mevs=2.0), seed=0, duration_s=0.3)
    _ev, src = res.all_events()
    assert abs(np.count_nonzero(src == SRC_TEXTURE) / 0.3 / 2e6 - 1.0) <= 0.2


def test_run_sim_reports_the_achieved_rate(tmp_path):
    out = run_sim("tiny", tmp_path / "rec", seed=0, duration_s=0.3, fmt="npz", progress=False, texture_rate_mevs=1.0)
    meta = json.loads((out / "scenario.json").read_text())
    tex = meta["texture"]
    assert tex["target_mevs"] == 1.0 and meta["physics"]["texture_rate_mevs"] == 1.0
    assert tex["achieved_mevs"] == pytest.approx(meta["events"]["by_source"]["texture"] / 0.3 / 1e6)
    assert abs(tex["achieved_mevs"] - 1.0) <= 0.2
    assert tex["total_mevs"] == pytest.approx(meta["events"]["rate_hz"] / 1e6)
    with np.load(out / "events.npz") as z:
        assert z["t"].size == meta["events"]["total"] and np.all(np.diff(z["t"]) >= 0)
    plain = run_sim("tiny", tmp_path / "plain", seed=0, duration_s=0.3, fmt="npz", progress=False)
    assert "texture" not in json.loads((plain / "scenario.json").read_text())


def test_cli_texture_rate(tmp_path, capsys):
    out = tmp_path / "rec"
    assert main(["-q", "sim", "tiny", "--out", str(out), "--duration", "0.2", "--format", "npz",
                 "--texture-rate", "0.5"]) == 0
    assert json.loads((out / "scenario.json").read_text())["texture"]["target_mevs"] == 0.5
    for bad in ("-1", "nan", "1000"):
        assert main(["-q", "sim", "tiny", "--out", str(tmp_path / "bad"), "--duration", "0.2",
                     "--texture-rate", bad]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"nvbm: error: texture rate (--texture-rate, Physics.texture_rate_mevs) {float(bad)!r}: "
                              "expected Mev/s in [0, 100]") and "\n" not in err
        assert not (tmp_path / "bad").exists()


def test_bad_texture_rate_in_physics_is_one_error():
    with pytest.raises(SimError, match=r"texture rate .* expected Mev/s in \[0, 100\]"):
        simulate(get_scenario("tiny").with_physics(texture_rate_mevs=500.0), duration_s=0.1)


@pytest.mark.slow  # 1.5 s of a 640 x 480 textured scene simulated, then the front end and filter over it
def test_front_end_identifies_the_landmarks_over_the_textured_ground(tmp_path, closed_loop):
    """paper-square-textured, 1.5 s (idle on the ground, then the take-off): 0 wrong identifications and
    most (window, landmark in view) pairs identified, as without the texture."""
    from nvbm.backend.pipeline import BackEnd
    from nvbm.evaluation import PixelTruth, frontend_metrics
    from nvbm.frontend.pipeline import FrontEnd, FrontEndConfig
    from nvbm.messages.recording import open_recording

    rec = open_recording(run_sim("paper-square-textured", tmp_path / "rec", seed=0, duration_s=1.5, fmt="npz",
                                 progress=False))
    meta = json.loads((rec.path / "scenario.json").read_text())
    assert meta["texture"]["fraction_of_events"] >= 0.6
    fe = FrontEnd(rec.rig, FrontEndConfig())
    nv = np.concatenate([o.nvbms for _s, _t, o in closed_loop(rec, fe, BackEnd(rec.rig)) if o.nvbms.shape[0]])
    m = frontend_metrics(rec.rig, rec.groundtruth(), nv, pixel_truth=PixelTruth.load(rec.path / "truth_projections.npz"),
                         t_range=(0.3, 1.5))
    assert m["wrong_identifications"] == 0
    assert m["identification_rate"] >= 0.9, m


def test_the_compiled_refractory_pass_delays_as_the_vectorised_one():
    from nvbm.sim.eventcam import apply_refractory, apply_refractory_compiled

    rng = np.random.default_rng(0)
    t = rng.uniform(0.0, 0.01, 50_000)
    pix = rng.integers(0, 300, t.size)
    last = np.full(300, -np.inf)
    last[:100] = 0.005  # some pixels fired late in the previous chunk
    a = apply_refractory(t, pix, last, 25e-6)
    b = apply_refractory_compiled(t, pix, last, 25e-6)
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-12)
    assert np.any(a > t)  # the case is not trivial: events were delayed
