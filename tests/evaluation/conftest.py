"""Fixtures of the evaluation tests."""

from __future__ import annotations

import pytest

from evaluation_scene import make_scene


@pytest.fixture
def scene(paper_rig):
    """:func:`evaluation_scene.make_scene` on the paper rig (no distortion)."""
    return make_scene(paper_rig)
