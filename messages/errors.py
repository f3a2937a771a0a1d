"""The project's root exception and the contract layer's errors.

Every package raises a subclass of :class:`NvbmError`; low-level failures (``ValueError``,
``OSError``, ``tomllib.TOMLDecodeError``) are turned into one of these at the boundary with a
message that says what was expected and where (file, line, key).
"""

from __future__ import annotations


class NvbmError(Exception):
    """Root of every error nvbm raises on purpose."""


class RigError(NvbmError):
    """A rig description (``rig.toml`` or ``calib.txt``) failed validation."""


class RecordingError(NvbmError):
    """A recording file is missing, malformed, or breaks the recording contract."""


def where(path: object, line: int | None = None, key: str | None = None) -> str:
    """Format a location as ``file:line`` or ``file [key]`` for error messages."""
    loc = str(path)
    if line is not None:
        loc = f"{loc}:{line}"
    if key is not None:
        loc = f"{loc} [{key}]"
    return loc
