"""nvbm simulator: scenarios, quadrotor trajectories, an event-camera model of flickering LEDs, an IMU.

``simulate(scenario, seed=, duration_s=)`` returns a :class:`SimResult` (IMU, ground truth, true
projections, lazily streamed event chunks); ``run_sim(name, out)`` writes a recording folder
(``miscalibrate=True``: ``rig.toml`` with seeded calibration errors, :mod:`sim.calibration_errors`,
and the truth beside it as ``rig_true.toml``). The simulation always runs on the true rig
(``Scenario.true_rig``: the scenario's rig with the physics' gravity direction, e.g. a rover on a
slope). Realism numbers the front end faces are in :mod:`sim.physics`; the scenarios in
:mod:`sim.scenarios`.
"""

if __name__ != "nvbm.sim":  # a bare `import sim` from a checkout would cache numba kernels under that name
    raise ImportError("import nvbm.sim, not sim: the project's folders install as the nvbm package")

from .calibration_errors import REAL_CALIBRATION, miscalibrate
from .errors import SimError
from .generate import SimResult, TruthProjections, run_sim, simulate
from .physics import Physics
from .scenarios import SCENARIOS, Scenario, get_scenario, list_scenarios
from .trajectory import Trajectory, TrajectorySpec

__all__ = [
    "SimError",
    "REAL_CALIBRATION",
    "miscalibrate",
    "SimResult",
    "TruthProjections",
    "run_sim",
    "simulate",
    "Physics",
    "SCENARIOS",
    "Scenario",
    "get_scenario",
    "list_scenarios",
    "Trajectory",
    "TrajectorySpec",
]
