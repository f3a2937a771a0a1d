"""Flag checks shared by the node commands (:mod:`nvbm.nodes`) and ``nvbm up`` (:mod:`nvbm.up`).

Numeric and list flags (rates, durations, waits, priorities, estimator and role names) are checked
before a recording is read, a session opened or a process started: a bad one is one
:class:`FlagError` line naming the flag and what it expects.
"""

from __future__ import annotations

import math

from nvbm.messages.errors import NvbmError


class UpError(NvbmError):
    """``nvbm up`` could not start or finish its processes."""


class FlagError(NvbmError):
    """A command-line flag's value is outside what the command accepts (checked before anything starts)."""


#: The roles of the nodes' liveliness tokens (``nvbm play --wait-for``).
ROLES = ("play", "frontend", "backend", "station")


def check_seconds(flag: str, value: float | None, *, zero: bool = False,
                  what: str = "a finite number of seconds") -> None:
    """``value`` of ``flag`` must be a finite number > 0 (>= 0 with ``zero``); ``None`` is accepted
    (the flag's default). Raises :class:`FlagError` naming the flag and what was expected."""
    if value is None:
        return
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not zero):
        raise FlagError(f"{flag} {value:g}: expected {what} {'>= 0' if zero else '> 0'}")


def check_rate(value: float) -> None:
    """``--rate``: the replay's speed factor, finite and > 0."""
    check_seconds("--rate", value, what="a finite speed factor (x real time)")


def check_realtime(flag: str, value: int) -> None:
    """A ``SCHED_RR`` priority flag: 0 (off) or 1..99."""
    if not 0 <= value <= 99:
        raise FlagError(f"{flag} {value}: expected a SCHED_RR priority 1..99 (0: off)")


def parse_estimators(spec: str, flag: str = "--estimators") -> tuple[str, ...]:
    """``"tdkf,smoother"`` -> ``("tdkf", "smoother")``: a non-empty comma list of the live estimators."""
    from nvbm.backend.node import ESTIMATORS

    names = tuple(e.strip() for e in spec.split(",") if e.strip())
    bad = [e for e in names if e not in ESTIMATORS]
    if bad or not names:
        raise FlagError(f"{flag} {spec!r}: expected a comma list of {', '.join(ESTIMATORS)}"
                        + (f" (unknown: {', '.join(bad)})" if bad else ""))
    return names


def parse_roles(spec: str, flag: str = "--wait-for") -> tuple[str, ...]:
    """``"frontend,backend"`` -> the roles (of :data:`ROLES`) a player waits for; ``""``: none."""
    names = tuple(r.strip() for r in spec.split(",") if r.strip())
    bad = [r for r in names if r not in ROLES]
    if bad:
        raise FlagError(f"{flag} {spec!r}: unknown role {', '.join(bad)}; expected a comma list of "
                        f"{', '.join(ROLES)} (empty: wait for none)")
    return names

def check_calibration_flags(miscalibrate: bool, seed: int | None, scale: float | None) -> None:
    """``nvbm sim``'s ``--calibration-seed N`` (an integer >= 0) and ``--calibration-scale S`` (finite,
    >= 0) need ``--miscalibrate``."""
    for flag, v in (("--calibration-seed", seed), ("--calibration-scale", scale)):
        if v is not None and not miscalibrate:
            raise FlagError(f"{flag} {v:g}: expected only with --miscalibrate (it shapes the calibration "
                            "errors that --miscalibrate draws)")
    if seed is not None and seed < 0:
        raise FlagError(f"--calibration-seed {seed}: expected an integer >= 0")
    if scale is not None and (not math.isfinite(scale) or scale < 0):
        raise FlagError(f"--calibration-scale {scale:g}: expected a finite factor >= 0 "
                        "(1: the declared sigmas, 0: the exact rig)")


#: ``--calibration``: the rig file as it is, or the smoother's online estimate (issue 16).
CALIBRATION_MODES = ("fixed", "online")


def check_calibration(value: str | None, flag: str = "--calibration") -> None:
    """``--calibration fixed|online`` (``None``: the default, chosen from the rig by :func:`calibration_mode`)."""
    if value is not None and value not in CALIBRATION_MODES:
        raise FlagError(f"{flag} {value!r}: expected fixed or online (default: online when the rig declares "
                        "[uncertainty], fixed otherwise)")


def calibration_mode(value: str | None, rig) -> str:
    """The mode ``--calibration value`` means for ``rig``: as given, else ``online`` when the rig
    declares an ``[uncertainty]`` table and ``fixed`` otherwise."""
    check_calibration(value)
    if value is not None:
        return value
    return "online" if rig.uncertainty.declared else "fixed"


def check_rover_model(value: str | None, flag: str = "--rover-model") -> None:
    """``--rover-model static|constant-velocity|imu`` (``None``: the default, chosen from the recording and
    the rig by :func:`nvbm.backend.rover.rover_model_for`)."""
    from nvbm.backend.rover import ROVER_MODELS

    if value is not None and value not in ROVER_MODELS:
        raise FlagError(f"{flag} {value!r}: expected static, constant-velocity or imu (default: imu when the "
                        "recording has a rover IMU and the rig a [rover_imu] table, static otherwise)")
