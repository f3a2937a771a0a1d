"""Key expressions (messages/keys.py): the design's layout, bad prefixes refused."""

from __future__ import annotations

import pytest

from nvbm.messages.keys import Keys, KeysError


def test_keys_follow_the_design():
    k = Keys("nvbm", "uav1", "rover1")
    assert k.events == "nvbm/uav1/events" and k.imu == "nvbm/uav1/imu" and k.nvbm == "nvbm/uav1/nvbm"
    assert k.tracks == "nvbm/uav1/tracks" and k.truth == "nvbm/truth/uav1"
    assert k.estimate("tdkf") == "nvbm/rover1/estimate/tdkf" and k.estimate("smoother") == "nvbm/rover1/estimate/smoother"
    assert k.alive("frontend", "uav1") == "nvbm/alive/frontend/uav1"
    assert k.parse_alive("nvbm/alive/backend/rover1") == ("backend", "rover1")
    assert k.parse_alive("other/alive/x/y") is None
    assert "events" not in k.link_streams() and k.events not in k.link_streams().values()
    assert Keys("lab/test").imu == "lab/test/uav/imu"
    for bad in ("a*", "a/**", "", "a b"):
        with pytest.raises(KeysError):
            Keys(bad)
