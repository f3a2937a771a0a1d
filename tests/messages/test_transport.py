"""Session handling (messages/transport.py) without a Zenoh peer."""

from __future__ import annotations

import pytest


def test_a_session_close_that_times_out_is_logged_not_raised(monkeypatch, caplog):
    """Zenoh's close can time out on a lossy link after a node did its work (the 20 % loss test saw
    it): open_session's exit logs it; an error raised inside the block still propagates."""
    import zenoh

    from nvbm.messages import transport

    closed = []

    class _Session:
        def close(self):
            closed.append(True)
            raise zenoh.ZError("close operation timed out!")

    monkeypatch.setattr(zenoh, "open", lambda cfg: _Session())
    with caplog.at_level("WARNING", logger="nvbm.messages.transport"):
        with transport.open_session(None) as s:
            assert isinstance(s, _Session)
    assert closed == [True] and "close operation timed out" in caplog.text
    with pytest.raises(RuntimeError, match="inside"):
        with transport.open_session(None):
            raise RuntimeError("inside")
    assert closed == [True, True]
