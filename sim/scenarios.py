"""Built-in scenarios: the paper's experiment (hover, square), a tilted rover, the Mars long-range conjecture.

Frames: L is the rover frame, z up, gravity ``[0, 0, -g]`` (a level rover; on a slope,
``Physics.rover_tilt_deg``, true gravity is tilted in L), rover body centred on the z axis
(3 x 3 x 3 m, x in [-1.5, 1.5], y in [-1.5, 1.5], z in [0, 3]); the UAV flies on the -x side
and yaws to face the rover. B: x forward (toward the rover), y left, z up along the thrust.
Camera (DVXplorer, 640 x 480, 45 deg horizontal FOV, fx = fy = 320 / tan(22.5 deg) = 772.5,
cx = 320, cy = 240) looks along body +x: ``R_CB = [[0,-1,0],[0,0,-1],[1,0,0]]``; its centre is
8 cm ahead of and 4 cm below the IMU (``t_CB = -R_CB [0.08, 0, -0.04] = [0, -0.04, -0.08]``);
``time_offset_s = 0.0032`` (t_camera = t_imu + 3.2 ms). IMU: 200 Hz, MTi-670 class
(gyro 1.2e-4 rad/s/sqrtHz, accel 5.9e-4 m/s^2/sqrtHz, bias walks 1e-5 rad/s^2/sqrtHz and
1e-4 m/s^3/sqrtHz). Landmark ``position_sigma_m`` = 1 mm.

- ``paper-hover``: 7 LEDs (200, 250, 300, 350, 400, 500, 600 Hz, 1300 mcd) ~1 m apart (nearest
  neighbour 0.84-1.3 m), not coplanar, 1.5 m of depth spread along x (the view direction);
  1 s idle on the ground at (-5, 0) (the top LEDs are out of view from there), 3 s take-off to
  1.5 m, then hover with a slow 3 cm wander; LED 300 Hz occluded 8.0-9.5 s. 20 s.
- ``paper-square``: same rover; take-off at (-4, -1.5), then a horizontal square
  (-4,-1.5) -> (-6.5,-1.5) -> (-6.5,1.5) -> (-4,1.5) at 1.5 m, 0.8 m/s^2 peak, 1.1-1.2 m/s peak, 1 s holds
  at the corners (legs 4.9-5.3 s, back at the start at ~28 s, then it repeats); range
  4.0-6.7 m; LED 500 Hz occluded 12.0-13.5 s. 30 s.
- ``paper-square-textured``, ``paper-square-dense``: paper-square over a textured ground
  (:mod:`sim.texture`; ``Physics.texture_rate_mevs`` 1.2 and 9.4 Mev/s of texture events: with
  paper-square's own 0.61 Mev/s, ~1.8 and ~10 Mev/s in all, 66 % and 94 % of it texture). 30 s.
- ``paper-slope``: paper-square's rover and flight, the rover parked on a slope of 8 deg roll
  (about L's x) and 5 deg pitch (about L's y): true gravity in L is 9.42 deg off L's -z
  (``g [-0.0872, 0.1386, -0.9865]``). The loop is a little wider, (-4,-2) -> (-7.5,-2) -> (-7.5,2)
  -> (-4,2), and 1.8 m above the slope (in L; the thrust follows true gravity, so the camera looks
  ~5 deg lower than on a level rover and at 1.5 m the top LEDs would leave the image near 4 m),
  for a range of 4.0-7.8 m to the rover's centre (0, 0, 1.5), 4.4-8.0 m to L's origin (what
  ``report.json``'s ``range_m`` measures); the written rig is level
  (what today's rigs say) and declares ``[uncertainty] gravity_tilt_deg = 10``; ``rig_true.toml``
  holds the true gravity direction. LED 500 Hz occluded 12.0-13.5 s. 30 s.
- ``mars-far``: Mars gravity 3.71; 7 LEDs on the rover's corners/faces 2-3 m apart
  (z 0.3..2.8 m, none aligned along the view direction), 10,600 mcd (inverse square: the 1300 mcd
  seen at 7 m gives the same irradiance at 20 m); a loop at 10-21 m range, 2.5-4 m altitude,
  0.35 m/s^2 peak (small tilt under Mars gravity); lens distortion
  k1 = -0.12, k2 = 0.04, p1 = 2e-4, p2 = -1e-4. 70 s.
- ``rover-drive``: a driving Jackal-class UGV carrying paper-square's LEDs, and its own IMU (200 Hz,
  mounted 90 deg yawed at ``t_LR = (0.25, -0.1, 0.45)`` m, clock 2.1 ms behind the camera's): it
  accelerates from 0.3 m/s to 1.2 m/s over 3 s, then drives at 1.1-1.3 m/s weaving 0.72 m at
  0.159 Hz (up to 1.5 m/s, turns of 30-40 deg/s at the crests) over uneven ground (roll within
  +-3 deg, pitch +-2.5 deg, heave 2 cm at 0.25-0.7 Hz); the UAV follows 3.8-6.6 m behind it at
  1.5 m (4.1-6.8 m to L's origin), half its weave sideways, heading toward it. 30 s.
- ``rover-creep``: the same rover at the paper's Perseverance speed, 0.043 m/s (from 0.03 m/s),
  weaving 0.05 m at 0.01 Hz (turns under 2 deg/s), roll within +-1 deg and pitch +-0.8 deg at 0.02-0.06 Hz; the same
  following UAV. 30 s.
- ``tiny``: a quick test scenario: 320 x 240 sensor (DVXplorer Lite geometry), 4 LEDs, 3 m
  range, a yawing hover that takes one LED out of view; 2 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from nvbm.messages.rig import Camera, CameraImu, ImuNoise, Landmark, Rig, RoverImu, Uncertainty

from .errors import SimError
from .physics import Physics
from .rover import RoverDriveSpec
from .trajectory import TrajectorySpec

PAPER_FREQS_HZ = (200.0, 250.0, 300.0, 350.0, 400.0, 500.0, 600.0)
R_CB = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
#: Camera centre in B: 8 cm forward, 4 cm below the IMU.
CAMERA_IN_B_M = np.array([0.08, 0.0, -0.04])
TIME_OFFSET_S = 0.0032


@dataclass(frozen=True)
class Scenario:
    """A complete simulation setup.

    Attributes:
        name, description: as listed by ``nvbm sim --list``.
        rig: the rig written to the recording (nominal LED frequencies); the simulation itself runs
            on :attr:`true_rig`.
        trajectory: what the UAV flies.
        physics: the effects and their magnitudes.
        duration_s: default duration, seconds.
        led_intensity_mcd: luminous intensity of every LED, mcd.
        occlusions: ``(landmark_id, t_start_s, t_end_s)`` intervals when that LED is hidden.
        truth_rate_hz: rate of the true landmark projections (``truth_projections.npz``).
        groundtruth_rate_hz: rate of ``groundtruth.txt`` (camera clock).
        chunk_s: event generation chunk, seconds.
        rover: how the rover drives and the UAV follows it (:mod:`sim.rover`; the rig then has a
            ``[rover_imu]``); None: the rover is parked and the UAV flies :attr:`trajectory` in L.
    """

    name: str
    description: str
    rig: Rig
    trajectory: TrajectorySpec
    physics: Physics = field(default_factory=Physics)
    duration_s: float = 20.0
    led_intensity_mcd: float = 1300.0
    occlusions: tuple[tuple[int, float, float], ...] = ()
    truth_rate_hz: float = 1000.0
    groundtruth_rate_hz: float = 200.0
    chunk_s: float = 0.25
    rover: RoverDriveSpec | None = None

    @property
    def true_rig(self) -> Rig:
        """The rig the simulation runs on: :attr:`rig` with gravity's direction in L from the physics
        (``Physics.rover_tilt_deg``; the physics is the truth, whatever the written rig declares)."""
        g_dir = self.physics.gravity_direction_L
        if g_dir == self.rig.imu.gravity_direction_L:
            return self.rig
        return replace(self.rig, imu=replace(self.rig.imu, gravity_direction_L=g_dir))

    def with_physics(self, **changes) -> "Scenario":
        """A copy with some physics fields changed (``SimError`` on an unknown field)."""
        try:
            return replace(self, physics=replace(self.physics, **changes))
        except TypeError as exc:
            raise SimError(f"scenario {self.name!r}: {exc}") from None


def _rig(
    positions,
    freqs=PAPER_FREQS_HZ,
    *,
    width: int = 640,
    height: int = 480,
    gravity: float = 9.81,
    distortion=(0.0, 0.0, 0.0, 0.0, 0.0),
) -> Rig:
    f = (width / 2.0) / math.tan(math.radians(22.5))
    f = round(f, 1)  # 772.5 for the DVXplorer
    lms = tuple(
        Landmark(i + 1, float(fr), np.asarray(p, dtype=np.float64), 1e-3)
        for i, (fr, p) in enumerate(zip(freqs, positions))
    )
    return Rig(
        camera=Camera(width, height, f, f, width / 2.0, height / 2.0, tuple(float(d) for d in distortion)),
        camera_imu=CameraImu(R_CB.copy(), -R_CB @ CAMERA_IN_B_M, TIME_OFFSET_S),
        imu=ImuNoise(200.0, 1.2e-4, 5.9e-4, 1.0e-5, 1.0e-4, gravity),
        landmarks=lms,
        source="<sim>",
    )


#: Paper rover LEDs (m, in L): ~1 m apart, depth spread 1.5 m along x, not coplanar.
PAPER_LED_POSITIONS = (
    (-1.0, -0.9, 1.0),
    (-1.0, 0.9, 1.0),
    (-0.5, 0.0, 1.8),
    (0.0, -0.8, 2.2),
    (0.0, 0.8, 2.2),
    (0.5, -0.5, 0.9),
    (0.5, 0.5, 1.6),
)

#: Mars rover LEDs: corners/faces of the 3 m rover, 2-3 m apart (nearest neighbour 1.95-2.9 m), z 0.3..2.8 m.
MARS_LED_POSITIONS = (
    (-1.5, -1.5, 0.3),
    (-1.5, 1.5, 0.3),
    (-1.5, 0.0, 2.8),
    (1.5, -1.5, 2.8),
    (1.5, 1.5, 2.8),
    (1.5, 0.0, 0.3),
    (0.0, -1.5, 1.55),
)


def paper_hover() -> Scenario:
    return Scenario(
        name="paper-hover",
        description="paper replica: take-off and hover 5 m from the 7-LED rover (20 s)",
        rig=_rig(PAPER_LED_POSITIONS),
        trajectory=TrajectorySpec(start_xy=(-5.0, 0.0), takeoff_alt_m=1.5, look_at=(0.0, 0.0, 1.5)),
        duration_s=20.0,
        occlusions=((3, 8.0, 9.5),),
    )


def paper_square() -> Scenario:
    loop = ((-6.5, -1.5, 1.5), (-6.5, 1.5, 1.5), (-4.0, 1.5, 1.5), (-4.0, -1.5, 1.5))
    return Scenario(
        name="paper-square",
        description="paper replica: take-off, then a 2.5 x 3 m square at 4-7 m facing the rover (30 s)",
        rig=_rig(PAPER_LED_POSITIONS),
        trajectory=TrajectorySpec(
            start_xy=(-4.0, -1.5), takeoff_alt_m=1.5, loop=loop, max_accel_mps2=0.8, hold_s=1.0,
            look_at=(0.0, 0.0, 1.5),
        ),
        duration_s=30.0,
        occlusions=((6, 12.0, 13.5),),
    )


#: Texture rates of the textured paper-square scenarios, Mev/s: paper-square's own events (LEDs, noise,
#: hot pixels, lamp) average 0.61 Mev/s over its 30 s, so these make ~1.8 and ~10 Mev/s in all.
TEXTURED_MEVS = 1.2
DENSE_MEVS = 9.4


def _over_texture(name: str, what: str, mevs: float) -> Scenario:
    """paper-square over a textured ground making ``mevs`` Mev/s of texture events."""
    base = paper_square()
    return replace(base, name=name, description=f"paper-square over {what}: {mevs:g} Mev/s of texture events (30 s)",
                   physics=replace(base.physics, texture_rate_mevs=mevs))


def paper_square_textured() -> Scenario:
    return _over_texture("paper-square-textured", "a textured ground", TEXTURED_MEVS)


def paper_square_dense() -> Scenario:
    return _over_texture("paper-square-dense", "a dense texture", DENSE_MEVS)


#: paper-slope's slope: (roll about L's x, pitch about L's y), degrees.
SLOPE_TILT_DEG = (8.0, 5.0)


def paper_slope() -> Scenario:
    loop = ((-7.5, -2.0, 1.8), (-7.5, 2.0, 1.8), (-4.0, 2.0, 1.8), (-4.0, -2.0, 1.8))
    rig = replace(_rig(PAPER_LED_POSITIONS), uncertainty=Uncertainty(gravity_tilt_deg=10.0))
    return Scenario(
        name="paper-slope",
        description="paper-square's rover on an 8 deg roll / 5 deg pitch slope (level rig, gravity_tilt_deg "
        "declared), a 3.5 x 4 m loop at 4.4-8 m (30 s)",
        rig=rig,
        trajectory=TrajectorySpec(
            start_xy=(-4.0, -2.0), takeoff_alt_m=1.8, loop=loop, max_accel_mps2=0.8, hold_s=1.0,
            look_at=(0.0, 0.0, 1.5),
        ),
        physics=Physics(rover_tilt_deg=SLOPE_TILT_DEG),
        duration_s=30.0,
        occlusions=((6, 12.0, 13.5),),
    )


def mars_far() -> Scenario:
    loop = ((-21.0, -3.0, 3.5), (-21.0, 3.0, 4.0), (-12.0, 3.0, 2.5), (-10.0, -2.0, 2.5))
    return Scenario(
        name="mars-far",
        description="Mars conjecture: g = 3.71, LEDs 3 m apart, 10,600 mcd, 10-21 m range, distorted lens (70 s)",
        rig=_rig(MARS_LED_POSITIONS, gravity=3.71, distortion=(-0.12, 0.04, 2e-4, -1e-4, 0.0)),
        trajectory=TrajectorySpec(
            start_xy=(-10.0, -2.0), takeoff_alt_m=2.5, takeoff_s=5.0, loop=loop, max_accel_mps2=0.35,
            hold_s=2.0, look_at=(0.0, 0.0, 1.55), wander_m=0.05,
        ),
        duration_s=70.0,
        led_intensity_mcd=10600.0,
    )


def tiny() -> Scenario:
    positions = ((-0.5, -0.6, 0.8), (-0.5, 0.6, 0.8), (0.3, 0.0, 1.6), (0.0, -0.3, 1.2))
    return Scenario(
        name="tiny",
        description="quick test: 320x240 sensor, 4 LEDs at 3 m, hover with a yaw swing (2 s)",
        rig=_rig(positions, (200.0, 300.0, 400.0, 600.0), width=320, height=240),
        trajectory=TrajectorySpec(
            start_xy=(-3.0, 0.0), ground_idle_s=0.2, takeoff_s=1.0, takeoff_alt_m=1.2,
            look_at=(0.0, 0.0, 1.2), wander_hz=(0.4, 0.8), yaw_wander_deg=18.0,
        ),
        physics=Physics(lamp_center_px=(280.0, 30.0)),
        duration_s=2.0,
        occlusions=((4, 1.2, 1.5),),
    )


#: The driving rover's own IMU: 200 Hz, rover-grade MEMS noise, mounted yawed 90 deg (x_R along L's y).
ROVER_IMU = RoverImu(
    R_LR=np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
    t_LR=np.array([0.25, -0.1, 0.45]),
    rate_hz=200.0,
    gyro_noise_density=1.7e-4,
    accel_noise_density=1.0e-3,
    gyro_random_walk=2.0e-5,
    accel_random_walk=2.0e-4,
    time_offset_s=-0.0021,
)


def _rover_scenario(name: str, description: str, drive: RoverDriveSpec) -> Scenario:
    return Scenario(
        name=name,
        description=description,
        rig=replace(_rig(PAPER_LED_POSITIONS), rover_imu=ROVER_IMU),
        trajectory=TrajectorySpec(look_at=(0.0, 0.0, drive.look_z)),  # wander and yaw wander of the follower
        duration_s=30.0,
        rover=drive,
    )


def rover_drive() -> Scenario:
    return _rover_scenario(
        "rover-drive",
        "a Jackal-like rover driving up to 1.5 m/s, 30-40 deg/s turns, rolling +-3 / pitching +-2.5 deg; the UAV "
        "following 4-7 m away (30 s)",
        RoverDriveSpec(),
    )


def rover_creep() -> Scenario:
    return _rover_scenario(
        "rover-creep",
        "the rover creeping at Perseverance's 0.043 m/s over gentle ground; the UAV following 4-7 m away (30 s)",
        RoverDriveSpec(start_mps=0.03, cruise_mps=0.043, ramp_s=10.0, speed_var_mps=0.005, speed_var_hz=0.02,
                       weave_m=0.05, weave_hz=0.01, roll_deg=1.0, pitch_deg=0.8, bumps_hz=(0.02, 0.06),
                       heave_m=0.01),
    )


SCENARIOS: dict[str, Callable[[], Scenario]] = {
    "paper-hover": paper_hover,
    "paper-square": paper_square,
    "mars-far": mars_far,
    "paper-slope": paper_slope,
    "tiny": tiny,
    "rover-drive": rover_drive,
    "rover-creep": rover_creep,
    "paper-square-textured": paper_square_textured,
    "paper-square-dense": paper_square_dense,
}


def get_scenario(name: str) -> Scenario:
    """The built-in scenario called ``name`` (``SimError`` listing the known names otherwise)."""
    try:
        return SCENARIOS[name]()
    except KeyError:
        raise SimError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})") from None


def list_scenarios() -> list[tuple[str, str]]:
    """(name, one-line description) of every built-in scenario."""
    return [(name, make().description) for name, make in SCENARIOS.items()]
