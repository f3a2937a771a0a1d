"""nvbm simulator: scenarios, quadrotor trajectories, an event-camera model of flickering LEDs, an IMU.

``simulate(scenario, seed=, duration_s=)`` returns a :class:`SimResult` (IMU, ground truth, true
projections, lazily streamed event chunks); ``run_sim(name, out)`` writes a recording folder.
Realism numbers the front end faces are in :mod:`sim.physics`; the scenarios in
:mod:`sim.scenarios`.
"""

if __name__ != "nvbm.sim":  # a bare `import sim` from a checkout would cache numba kernels under that name
    raise ImportError("import nvbm.sim, not sim: the project's folders install as the nvbm package")

from .errors import SimError
from .generate import SimResult, TruthProjections, run_sim, simulate
from .physics import Physics
from .scenarios import SCENARIOS, Scenario, get_scenario, list_scenarios
from .trajectory import Trajectory, TrajectorySpec

__all__ = [
    "SimError",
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
