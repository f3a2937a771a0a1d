"""Compare two `nvbm run` output folders file by file: byte-identical, or the largest difference per column.

    python bench/compare_runs.py RUN_A RUN_B

Used to show that a restructure changes no output: make RUN_A with the release before and RUN_B
with this one, on the same recording (e.g. ``nvbm sim paper-square --seed 0 --duration 12
--format npz --out rec``, then ``nvbm run rec --out RUN --no-plots`` in each checkout). Exit code
0 when every compared file is byte-identical, 1 otherwise (the differences printed).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

FILES = ("nvbm.csv", "tracks.csv", "tdkf.tum", "smoother.tum", "smoother_batch.tum")


def _table(path: Path) -> np.ndarray:
    skip = 1 if path.suffix == ".csv" else 0
    return np.atleast_2d(np.loadtxt(path, delimiter="," if path.suffix == ".csv" else None, skiprows=skip))


def compare(a: Path, b: Path) -> bool:
    same = True
    for name in FILES:
        fa, fb = a / name, b / name
        if not fa.exists() and not fb.exists():
            continue
        if not (fa.exists() and fb.exists()):
            print(f"{name}: only in {'A' if fa.exists() else 'B'}")
            same = False
            continue
        if fa.read_bytes() == fb.read_bytes():
            print(f"{name}: byte-identical ({fa.stat().st_size:,} bytes)")
            continue
        same = False
        ta, tb = _table(fa), _table(fb)
        if ta.shape != tb.shape:
            print(f"{name}: differs, {ta.shape[0]} vs {tb.shape[0]} rows")
            continue
        d = np.abs(ta - tb).max(axis=0)
        rows = int(np.any(ta != tb, axis=1).sum())
        print(f"{name}: {rows} of {ta.shape[0]} rows differ; largest difference per column: "
              + " ".join(f"{x:.2g}" for x in d))
    return same


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_a", type=Path)
    p.add_argument("run_b", type=Path)
    args = p.parse_args()
    return 0 if compare(args.run_a, args.run_b) else 1


if __name__ == "__main__":
    sys.exit(main())
