"""The recording modules import in any order: messages.recording imports the format modules and
the registry imports messages.recording (inside its ECD backend), so a cycle would show up as an
ImportError in a fresh interpreter that imports one of them first."""

from __future__ import annotations

import subprocess
import sys

import pytest

MODULES = [
    "nvbm.messages.recording",
    "nvbm.messages.formats",
    "nvbm.messages.formats.registry",
    "nvbm.messages.formats.checks",
    "nvbm.messages.formats.common",
    "nvbm.messages.formats.ecd",
    "nvbm.messages.formats.npz",
    "nvbm.messages.formats.hdf5",
    "nvbm.messages.validate",
]


@pytest.mark.parametrize("first", MODULES)
def test_imports_first_in_a_fresh_interpreter(first):
    code = (
        f"import {first}\n"
        "from nvbm.messages.formats import open_any\n"
        "from nvbm.messages.recording import Recording, open_recording, read_events, write_recording\n"
        "from nvbm.messages.formats.registry import _open_ecd\n"
        "import nvbm.messages.formats.ecd as ecd, nvbm.messages.formats.npz as npz\n"
        "assert ecd.EVENTS_TXT == 'events.txt' and npz.EVENTS_NPZ == 'events.npz'\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
