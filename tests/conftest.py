"""Shared test factories: rigs, paths to the shared real samples, the offline closed loop."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

from nvbm.messages.rig import Rig
from cli_checks import forbid_starting_work
from rig_factory import PAPER_FREQS, make_rig  # noqa: F401 (re-exported for the tests that import it from here)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

# Property-based tests (marker `property`): "ci" is the bounded default of `make test` --
# derandomized, so every run tries the same examples and a CI failure reproduces; "fuzz"
# (`make fuzz`, HYPOTHESIS_PROFILE=fuzz) tries thousands of random ones per test. No deadline:
# the machine is shared and tests do not assert on wall-clock time. No example database: the
# falsifying example is printed.
settings.register_profile("ci", max_examples=50, deadline=None, derandomize=True, database=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("fuzz", max_examples=2000, deadline=None, database=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

#: Tests that start node processes, simulate seconds of recording in a fixture, or build and install a
#: wheel: marked ``slow`` here, by what they use, so that ``make test-fast`` (``-m "not slow"``) leaves
#: them out of the edit loop; ``make test`` runs everything.
SLOW_FIXTURES = {"cluster", "square3", "square_long", "steps", "calibration_flight", "miscalibrated_runs"}
SLOW_FILES = {"test_faults_local.py", "test_input_boundary.py", "test_netns_faults.py", "test_nvbm_up.py",
              "test_wheel.py", "test_recorder_partial.py", "test_run_e2e.py", "test_evo_mcap_outputs.py"}


@pytest.fixture
def nothing_may_start(monkeypatch):
    """Any attempt to read a recording or rig, open a Zenoh session, prepare an output or start a process fails."""
    forbid_starting_work(monkeypatch)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in SLOW_FILES or SLOW_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


@pytest.fixture
def paper_rig() -> Rig:
    return make_rig()


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.fail(f"the shared samples are missing: expected {SHARED_DATA} (CI keeps ../shared beside the repo)")
    return SHARED_DATA


def run_closed_loop(rec, fe, be, *, batch_events: int = 200_000, until_s: float | None = None):
    """Drive a ``FrontEnd`` and a ``BackEnd`` through a recording as ``nvbm run`` does: each event
    batch, then the IMU samples it covers, each one through the front end, the filter (its tracks)
    and the filter's feedback to the LTKF. Yields ``(sample, t_cam, output)``: ``sample`` is ``None``
    (``t_cam`` NaN) for an event batch's own output. ``until_s``: stop after the batch that takes the
    IMU past this long from its first sample."""
    imu = rec.imu()
    t_cam = imu["t"] + rec.rig.camera_imu.time_offset_s
    k = 0
    for batch in rec.events(batch_events=batch_events):
        yield None, float("nan"), fe.process_events(batch, close_windows=False)
        k_end = int(np.searchsorted(t_cam, batch["t"][-1], side="right"))
        for j in range(k, k_end):
            sample = imu[j : j + 1]
            o = fe.process_imu(sample)
            be.process_imu(sample)
            be.process_tracks(o.tracks)
            fe.set_estimate(be.feedback())  # the LTKF gets v and Z as in the normal run
            yield sample, float(t_cam[j]), o
        k = k_end
        if until_s is not None and k and t_cam[k - 1] - t_cam[0] > until_s:
            return


@pytest.fixture(scope="session")
def closed_loop():
    """:func:`run_closed_loop` (a fixture, so that tests in any folder can use it)."""
    return run_closed_loop
