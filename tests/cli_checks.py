"""Checks shared by the tests of bad CLI flags (importable by name: ``from cli_checks import one_error_line``).

A bad flag must give one line ``nvbm: error: ...`` and exit 2 *before* anything starts: the
``nothing_may_start`` fixture (tests/conftest.py) makes every way of starting work fail the test.
"""

from __future__ import annotations

import pytest


def forbid_starting_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Reading a recording or rig, opening a Zenoh session, preparing an output folder, asking for real-time
    priorities or starting a process fails the test from here on."""
    import nvbm.messages.formats
    import nvbm.messages.transport
    import nvbm.nodes
    import nvbm.up

    def forbidden(*_a, **_k):
        raise AssertionError("started work before the flags were checked")

    monkeypatch.setattr(nvbm.messages.formats, "open_any", forbidden)
    monkeypatch.setattr(nvbm.messages.transport, "open_session", forbidden)
    monkeypatch.setattr(nvbm.nodes, "_load_rig", forbidden)
    monkeypatch.setattr(nvbm.up, "resolve_recording", forbidden)
    monkeypatch.setattr(nvbm.up, "realtime_permitted", forbidden)
    monkeypatch.setattr(nvbm.up, "prepare_dir", forbidden)
    monkeypatch.setattr(nvbm.up.subprocess, "Popen", forbidden)


def one_error_line(capsys: pytest.CaptureFixture, starts: str) -> str:
    """The one line on stderr, which starts with ``nvbm: error: <starts>``."""
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"nvbm: error: {starts}"), err
    return err[0]
