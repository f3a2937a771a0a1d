"""nvbm simulator: scenarios, quadrotor trajectories, an event-camera model of flickering LEDs, an IMU.

``simulate(scenario, seed=, duration_s=)`` returns a :class:`SimResult` (IMU, ground truth, true
projections, lazily streamed event chunks); ``run_sim(name, out)`` writes a recording folder
(``miscalibrate=True``: ``rig.toml`` with seeded calibration errors, :mod:`sim.calibration_errors`,
and the truth beside it as ``rig_true.toml``). The simulation always runs on the true rig
(``Scenario.true_rig``: the scenario's rig with the physics' gravity direction, e.g. a rover on a
slope). A driving rover (``Scenario.rover``, :mod:`sim.rover`: ``rover-drive``, ``rover-creep``)
moves in the world with the UAV following it; ``T_LB = T_WL^-1 T_WB`` and the rover's own IMU is
recorded too. A textured ground (``Physics.texture_rate_mevs`` > 0, :mod:`sim.texture`;
``paper-square-textured``, ``paper-square-dense``, ``nvbm sim --texture-rate MEVS``) adds the
background events a moving camera sees over terrain, at a calibrated mean rate. Realism numbers
the front end faces are in :mod:`sim.physics`, with what is not modelled (among it the rover's
body and any texture but the ground's); the scenarios in :mod:`sim.scenarios`.
"""

if __name__ != "nvbm.sim":  # a bare `import sim` from a checkout would cache numba kernels under that name
    raise ImportError("import nvbm.sim, not sim: the project's folders install as the nvbm package")

from .calibration_errors import REAL_CALIBRATION, miscalibrate
from .errors import SimError
from .generate import SimResult, TruthProjections, run_sim, simulate
from .physics import Physics
from .rover import RelativeTrajectory, RoverDriveSpec, RoverPath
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
    "RoverDriveSpec",
    "RoverPath",
    "RelativeTrajectory",
    "SCENARIOS",
    "Scenario",
    "get_scenario",
    "list_scenarios",
    "Trajectory",
    "TrajectorySpec",
]
