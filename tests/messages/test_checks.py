"""The shared config checks: one wording, bools and non-finite values refused."""

from __future__ import annotations

import math

import pytest

from nvbm.backend.pnp import PnpSolver
from nvbm.backend.tdkf import Tdkf
from nvbm.messages.checks import require_non_negative, require_positive


@pytest.mark.parametrize("bad", [0, -1.0, math.nan, math.inf, True, "1", None])
def test_require_positive_names_owner_field_and_value(bad):
    with pytest.raises(ValueError, match=r"^Cfg\.width: expected a finite number > 0, got "):
        require_positive("Cfg", ok=1.0, width=bad)


def test_require_non_negative_accepts_zero_only_there():
    require_non_negative("Cfg", a=0, b=2.5)
    require_positive("Cfg", a=1e-300, b=7)
    with pytest.raises(ValueError, match=r"Cfg\.a: expected a finite number >= 0"):
        require_non_negative("Cfg", a=-1e-9)


def test_estimators_use_the_shared_check():
    with pytest.raises(ValueError, match=r"^Tdkf\.accel_noise_density: expected a finite number > 0"):
        Tdkf(accel_noise_density=math.nan, accel_bias_random_walk=1e-4)
    from nvbm.sim.scenarios import get_scenario

    with pytest.raises(ValueError, match=r"^PnpSolver\.sigma_px: expected a finite number > 0"):
        PnpSolver(get_scenario("tiny").rig, sigma_px=0.0)
