"""The project's root exception and the contract layer's errors.

Every package raises a subclass of :class:`NvbmError`; low-level failures (``ValueError``,
``OSError``, ``tomllib.TOMLDecodeError``) are turned into one of these at the boundary with a
message that says what was expected and where (file, line, key).
"""

from __future__ import annotations

import re

#: A line of a wrapped library message that only draws (``  |``, ``^---``, ``~~~``): dropped.
_DECORATION = re.compile(r"^[\s|^~\-]*$")


def one_line(text: str) -> str:
    """``text`` on one line: its lines stripped and joined by spaces, drawing-only lines dropped.

    Messages of wrapped libraries (a YAML parser's caret diagram, zenoh's JSON5 report) span
    several lines; the CLI promises one line ``nvbm: error: ...`` per error.
    """
    if "\n" not in text and "\r" not in text:
        return text
    lines = [ln.strip() for ln in text.splitlines()]
    return " ".join(ln for ln in lines if ln and not _DECORATION.match(ln))


class NvbmError(Exception):
    """Root of every error nvbm raises on purpose. Its text is always one line (:func:`one_line`)."""

    def __str__(self) -> str:
        return one_line(super().__str__())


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
