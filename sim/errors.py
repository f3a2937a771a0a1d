"""The simulator's errors."""

from __future__ import annotations

from nvbm.messages.errors import NvbmError


class SimError(NvbmError):
    """A scenario name, a simulation parameter or a duration is not what the simulator accepts."""
