"""The live front end's rover rate, carried from the back end's estimates to each sample
(frontend/gyro.py extrapolate_rate; frontend/node.py _relative_gyro)."""

import numpy as np
import pytest

from nvbm.frontend.gyro import extrapolate_rate


def _rover_rate(t):
    """A weaving, rolling rover: 0.6 rad/s yaw at 0.16 Hz, 0.23 rad/s roll at 0.7 Hz (rad/s, in L)."""
    return np.stack([0.23 * np.sin(2 * np.pi * 0.7 * t), 0.0 * t, 0.6 * np.sin(2 * np.pi * 0.16 * t + 0.3)], -1)


@pytest.mark.parametrize("age_s", [0.005, 0.02, 0.05])
def test_the_line_beats_holding_the_newest_rate(age_s):
    rng = np.random.default_rng(3)
    err_hold, err_line = [], []
    for t_new in np.arange(0.5, 6.0, 0.037):
        t = t_new - 0.005 * np.arange(16)[::-1]
        w = _rover_rate(t) + rng.normal(0, 2.4e-3, (16, 3))  # the rover gyro's noise per 200 Hz sample
        truth = _rover_rate(np.array([t_new + age_s]))[0]
        err_hold.append(np.linalg.norm(w[-1] - truth))
        err_line.append(np.linalg.norm(extrapolate_rate(t, w, t_new + age_s) - truth))
    hold, line = np.mean(err_hold), np.mean(err_line)
    # measured: hold 5.5 / 16 / 40 mrad/s, line 2.8 / 4.5 / 9.6 mrad/s at 5 / 20 / 50 ms; stated
    # tolerance: at 20 ms and more the line at most half the hold's error, at one sample below it
    if age_s >= 0.02:
        assert line < 0.5 * hold, (hold, line)
    else:
        assert line < hold, (hold, line)


def test_few_samples_hold_the_newest():
    w = np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    np.testing.assert_array_equal(extrapolate_rate(np.array([0.0, 0.005]), w, 0.02), w[-1])
    # samples older than the span are not fitted: a step long ago does not tilt the line
    t = np.array([0.0, 0.2, 0.205, 0.21])
    w = np.array([[5.0, 5.0, 5.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    np.testing.assert_allclose(extrapolate_rate(t, w, 0.23), [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="no samples"):
        extrapolate_rate(np.empty(0), np.empty((0, 3)), 0.0)


def test_node_relative_gyro_uses_the_rate_carried_to_the_sample():
    from collections import deque

    from test_overload import FAST, FakeIO  # the node's I/O stand-ins

    from nvbm.frontend.node import FrontendNode
    from nvbm.messages.events import make_imu
    from nvbm.messages.keys import Keys
    from nvbm.sim.scenarios import get_scenario

    node = FrontendNode(get_scenario("paper-square").rig, Keys(), FakeIO(), FakeIO(), sync_s=0.0, shed=FAST)
    c, s = np.cos(0.4), np.sin(0.4)
    R_LB = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def w_L(t):  # a rover rate ramping at 1 rad/s^2 about z
        return np.array([0.0, 0.05, 0.3 + 1.0 * t])

    ts = 1.0 + 0.005 * np.arange(6)
    node._rover_rates = deque([(t, R_LB, w_L(t)) for t in ts], maxlen=16)
    gyro = np.array([0.1, -0.2, 0.7])
    sample = make_imu([0.0], np.array([[0.0, 0.0, 9.81]]), gyro[None])
    t_cam = ts[-1] + 0.02  # 20 ms after the newest estimate (within stale_s)
    out = node._relative_gyro(sample, t_cam)
    got = np.array([out["gx"][0], out["gy"][0], out["gz"][0]])
    np.testing.assert_allclose(got, gyro - R_LB.T @ w_L(t_cam), atol=1e-9)  # not the held 20 ms-old rate
    assert node.relative_gyro_imu == 1
    # older than stale_s: the sample unchanged (gyro-only, a static-rover model)
    out = node._relative_gyro(sample, ts[-1] + node.fe.config.ltkf.stale_s + 0.01)
    np.testing.assert_array_equal(out["gz"], sample["gz"])
