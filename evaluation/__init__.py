"""Evaluation against ground truth: metrics, the markdown report, the plots (evo's ``core``).

A library, no process of its own: the offline runner (``nvbm run``), the ground station and a
calibration use it alike. It takes and returns arrays and dicts -- ``POSE_DTYPE`` ground truth,
``ESTIMATE_DTYPE``/``NVBM_DTYPE``/``TRACK_DTYPE`` rows, the rig -- and writes only what it is asked
to (``report.md``, the PNG plots); reading recordings and run folders is the caller's job.

Modules: ``metrics`` (interpolated ground truth, true projections, front-end and pose errors),
``report`` (``report.md``: this run beside the paper's Tables I and II), ``plots`` (matplotlib,
Agg backend, imported when a plot is made).
"""

if __name__ != "nvbm.evaluation":  # a bare `import evaluation` from a checkout: one namespace, as the other folders
    raise ImportError("import nvbm.evaluation, not evaluation: the project's folders install as the nvbm package")

from .metrics import PixelTruth, PoseInterpolator, frontend_metrics, pose_metrics, true_projections
from .plots import make_plots
from .report import PAPER_TABLE_I, PAPER_TABLE_II, report_md, table_i_rows, write_report_md

__all__ = [
    "PoseInterpolator",
    "PixelTruth",
    "true_projections",
    "frontend_metrics",
    "pose_metrics",
    "report_md",
    "write_report_md",
    "table_i_rows",
    "PAPER_TABLE_I",
    "PAPER_TABLE_II",
    "make_plots",
]
