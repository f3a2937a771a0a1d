"""Zenoh key expressions of nvbm (DESIGN.md, "Messages and keys"), all under a configurable prefix.

```
<prefix>/<uav>/events                 raw event packets -- same host only, never on a vehicle link
<prefix>/<uav>/imu                    IMU batches (front end -> back end)
<prefix>/<uav>/nvbm                   NVBM windows
<prefix>/<uav>/tracks                 LTKF tracks at the IMU rate
<prefix>/<rover>/estimate/tdkf        filter estimates
<prefix>/<rover>/estimate/smoother    smoother estimates
<prefix>/<rover>/calibration          the back end's current calibration (low rate; version changes)
<prefix>/<rover>/rover_imu            the rover's own IMU (rover bus; rover IMU clock, frame R)
<prefix>/<rover>/clock/ping           the back end's clock-sync requests (messages/clocksync.py)
<prefix>/<uav>/clock/pong             the front end's answers
<prefix>/truth/<uav>                  ground truth (a player of a recording that has it)
<prefix>/status/<role>/<name>         heartbeats
<prefix>/alive/<role>/<name>          liveliness tokens
```

Who puts and who takes the calibration (:data:`CALIBRATION_ROLES`): the back end (its TDKF
host and its smoother client) puts it; the UAV's front end (the LTKF's undistortion), the back
end's TDKF (when the smoother runs in another process) and the station take it.

Who puts and who takes the rover's IMU (:data:`ROVER_IMU_ROLES`): a process on the rover -- its
IMU driver, or the rover-side player of a recording (``nvbm play --role rover``) -- puts it, as
:class:`~nvbm.messages.wire.ImuBatch` messages; never the UAV (its certificate may not put rover
keys once the links are secured). The back end (the TDKF and the smoother) and the station take it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .errors import NvbmError

ROLES = ("play", "frontend", "backend", "station")
#: The calibration key's publishers and subscribers, by role.
CALIBRATION_ROLES = {"put": ("backend",), "take": ("frontend", "backend", "station")}
#: The rover IMU key's publishers and subscribers, by role: ``rover`` is a process on the rover
#: (its IMU driver, or ``nvbm play --role rover``: node role ``rover_play`` under the rover's name,
#: a rover process in :data:`VEHICLE_ROLES`, so a UAV's certificate may never put it).
ROVER_IMU_ROLES = {"put": ("rover_play",), "take": ("backend", "station")}
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


class KeysError(NvbmError):
    """A prefix or vehicle name is not a valid single key chunk."""


@dataclass(frozen=True)
class Keys:
    """The key expressions for one UAV / rover pair.

    Args:
        prefix: first chunk(s) of every key (``"nvbm"``; may contain ``/``).
        uav, rover: vehicle names (one chunk each: letters, digits, ``_``, ``-``).
    """

    prefix: str = "nvbm"
    uav: str = "uav"
    rover: str = "rover"

    def __post_init__(self) -> None:
        chunks = self.prefix.split("/")
        for what, names in (("prefix", chunks), ("uav", [self.uav]), ("rover", [self.rover])):
            for n in names:
                if not _NAME.match(n):
                    raise KeysError(f"key {what} {n!r}: expected letters, digits, '_' or '-' (no wildcards, no '/')")

    @property
    def events(self) -> str:
        return f"{self.prefix}/{self.uav}/events"

    @property
    def imu(self) -> str:
        return f"{self.prefix}/{self.uav}/imu"

    @property
    def nvbm(self) -> str:
        return f"{self.prefix}/{self.uav}/nvbm"

    @property
    def tracks(self) -> str:
        return f"{self.prefix}/{self.uav}/tracks"

    def estimate(self, source: str) -> str:
        return f"{self.prefix}/{self.rover}/estimate/{source}"

    @property
    def estimates(self) -> str:
        """Every estimator's estimates (wildcard)."""
        return f"{self.prefix}/{self.rover}/estimate/*"

    @property
    def calibration(self) -> str:
        """The current calibration (:class:`~nvbm.messages.wire.CalibrationMsg`), put by the back end."""
        return f"{self.prefix}/{self.rover}/calibration"

    @property
    def rover_imu(self) -> str:
        """The rover's own IMU (:class:`~nvbm.messages.wire.ImuBatch`, rover IMU clock, frame R), put on
        the rover (:data:`ROVER_IMU_ROLES`)."""
        return f"{self.prefix}/{self.rover}/rover_imu"

    @property
    def clock_ping(self) -> str:
        """The back end's clock-sync requests (:class:`~nvbm.messages.wire.ClockSync`)."""
        return f"{self.prefix}/{self.rover}/clock/ping"

    @property
    def clock_pong(self) -> str:
        """The front end's answers to them."""
        return f"{self.prefix}/{self.uav}/clock/pong"

    @property
    def truth(self) -> str:
        return f"{self.prefix}/truth/{self.uav}"

    def status(self, role: str, name: str) -> str:
        return f"{self.prefix}/status/{role}/{name}"

    @property
    def all_status(self) -> str:
        return f"{self.prefix}/status/**"

    def alive(self, role: str, name: str) -> str:
        return f"{self.prefix}/alive/{role}/{name}"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/alive/**"

    def link_streams(self) -> dict[str, str]:
        """The streams that cross vehicle links (name -> key): never ``events``."""
        return {"imu": self.imu, "nvbm": self.nvbm, "tracks": self.tracks, "tdkf": self.estimate("tdkf"),
                "smoother": self.estimate("smoother"), "calibration": self.calibration, "truth": self.truth}

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """``(role, name)`` of a liveliness key, or ``None``."""
        head = f"{self.prefix}/alive/"
        if not key.startswith(head):
            return None
        parts = key[len(head):].split("/")
        return (parts[0], parts[1]) if len(parts) == 2 else None

    def stream_of(self, key: str) -> str:
        """The stream name of a key (``imu``, ``tdkf``, ``status`` ...), ``"?"`` when foreign."""
        for name, k in self.link_streams().items():
            if key == k:
                return name
        if key == self.events:
            return "events"
        if key == self.rover_imu:
            return "rover_imu"
        if key in (self.clock_ping, self.clock_pong):
            return "clock_ping" if key == self.clock_ping else "clock_pong"
        if key.startswith(f"{self.prefix}/status/"):
            return "status"
        return "?"


# ----------------------------------------------------------------------------- who puts and subscribes what
#: The vehicle roles of a deployment (a certificate's common name is ``ROLE/NAME``, :mod:`nvbm.pki`)
#: and the node roles each runs: a UAV the player (its sensor source) and the front end, a rover the
#: back end and the smoother (both node role ``backend``), the ground the station.
VEHICLE_ROLES: dict[str, tuple[str, ...]] = {"uav": ("play", "frontend"), "rover": ("backend", "rover_play"),
                                             "ground": ("station",)}

#: Per node role, the streams it puts on the vehicle link (names of :func:`link_key`). Every role
#: also puts its own ``status`` heartbeat and liveliness token. The nodes' link publishers are checked
#: against it (:class:`~nvbm.messages.transport.NodeIO`) and the rover's access control
#: (:mod:`nvbm.secure`) allows exactly this, so neither can drift from the other.
LINK_PUTS: dict[str, tuple[str, ...]] = {
    "play": ("truth",),
    "frontend": ("imu", "nvbm", "tracks", "clock_pong"),
    "backend": ("tdkf", "smoother", "calibration", "clock_ping"),
    "rover_play": ("rover_imu",),
    "station": (),
}
#: Per node role, the streams it subscribes on the vehicle link; every role also watches ``alive/**``.
LINK_SUBS: dict[str, tuple[str, ...]] = {
    "play": (),
    "frontend": ("tdkf", "calibration", "clock_ping"),
    "backend": ("imu", "tracks", "nvbm", "calibration", "rover_imu", "clock_pong"),
    "rover_play": (),
    "station": ("imu", "nvbm", "tracks", "tdkf", "smoother", "truth", "calibration", "status", "rover_imu"),
}
#: The UAV's same-host bus (never a vehicle link): the player puts, the front end subscribes.
LOCAL_PUTS: dict[str, tuple[str, ...]] = {"play": ("events", "imu")}
LOCAL_SUBS: dict[str, tuple[str, ...]] = {"frontend": ("events", "imu")}


def link_key(keys: Keys, stream: str) -> str:
    """The key expression of a stream name of :data:`LINK_PUTS` / :data:`LINK_SUBS` (``status``: every
    node's heartbeat, a wildcard; ``calibration``: the rover's published calibration)."""
    special = {"calibration": f"{keys.prefix}/{keys.rover}/calibration", "status": keys.all_status,
               "events": keys.events, "rover_imu": keys.rover_imu, "clock_ping": keys.clock_ping,
               "clock_pong": keys.clock_pong}
    if stream in special:
        return special[stream]
    streams = keys.link_streams()
    if stream not in streams:
        raise KeysError(f"stream {stream!r}: expected one of {', '.join([*streams, *special])}")
    return streams[stream]
