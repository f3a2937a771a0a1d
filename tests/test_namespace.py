"""The installed layout: every module imports through the nvbm namespace, and only through it."""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys

import pytest

import nvbm

SUBPACKAGES = ("messages", "frontend", "backend", "sim", "station", "evaluation")


def test_every_module_imports_through_nvbm():
    names = []
    for sub in SUBPACKAGES:
        pkg = importlib.import_module(f"nvbm.{sub}")
        names += [m.name for m in pkgutil.walk_packages(pkg.__path__, prefix=f"nvbm.{sub}.")]
    assert len(names) > 40  # all of them, not an empty walk
    for name in names:
        assert importlib.import_module(name).__name__ == name


@pytest.mark.parametrize("sub", SUBPACKAGES)
def test_a_bare_top_level_import_is_refused(sub, tmp_path):
    # from the checkout's root a bare name is on sys.path; numba would cache kernels under it
    root = nvbm.__path__[0].rsplit("/", 1)[0]
    out = subprocess.run([sys.executable, "-c", f"import {sub}"], cwd=root, capture_output=True, text=True)
    assert out.returncode != 0
    assert f"import nvbm.{sub}, not {sub}" in out.stderr


def test_backend_exports_load_lazily():
    out = subprocess.run([sys.executable, "-c", "import sys, nvbm.backend as b; b.Tdkf; b.BackEnd; "
                          "print('gtsam' in sys.modules); b.FixedLagSmoother; print('gtsam' in sys.modules)"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True"]
