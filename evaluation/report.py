"""``report.md``: this run beside the paper's Table I (accuracy) and Table II (execution time)."""

from __future__ import annotations

from pathlib import Path

#: Salah et al. 2022, Table I, "Ours" column.
PAPER_TABLE_I = {
    "max_pos_m": 0.0137,
    "mean_pos_m": 0.0052,
    "max_rot_deg": 2.16,
    "mean_rot_deg": 0.567,
    "range_m": 7.0,
    "pct_error": 0.074,
}
#: Salah et al. 2022, Table II, ms per call (Matlab, i7-10750H).
PAPER_TABLE_II = {
    "Polarity transition events": ("transitions", 0.003),
    "Unsupervised clustering": ("clustering", 0.12),
    "LTKF prediction": ("ltkf_predict", 0.47),
    "Madgwick filter": ("madgwick", 1.13),
    "PnP pose estimation": ("pnp", 0.97),
    "TDKF prediction": ("tdkf_predict", 0.24),
}
ESTIMATOR_TITLES = {"tdkf": "TDKF (filter)", "smoother": "GTSAM fixed-lag", "batch": "GTSAM batch"}


def _f(v, fmt: str) -> str:
    return "–" if v is None else format(v, fmt)


def table_i_rows(report: dict) -> list[str]:
    """Markdown rows of Table I: the paper's column beside each estimator of this run."""
    names = [n for n in ("tdkf", "smoother", "batch") if report.get(f"{n}_metrics", {}).get("n")]
    head = "| metric | paper (Salah et al. 2022) | " + " | ".join(ESTIMATOR_TITLES[n] for n in names) + " |"
    rows = [head, "|---|---|" + "---|" * len(names)]

    def row(label: str, paper: str, key, fmt: str) -> str:
        vals = []
        for n in names:
            m = report[f"{n}_metrics"]
            vals.append(_f(key(m), fmt))
        return f"| {label} | {paper} | " + " | ".join(vals) + " |"

    P = PAPER_TABLE_I
    rows += [
        row("max positioning error, per axis (m)", f"{P['max_pos_m']}", lambda m: m["position_max_axis_m"], ".4f"),
        row("mean positioning error, per axis (m)", f"{P['mean_pos_m']}", lambda m: m["position_mean_axis_m"], ".4f"),
        row("max orientation error, per axis (°)", f"{P['max_rot_deg']}", lambda m: m["orientation_max_axis_deg"], ".3f"),
        row("mean orientation error, per axis (°)", f"{P['mean_rot_deg']}", lambda m: m["orientation_mean_axis_deg"], ".3f"),
        row("range (m)", f"{P['range_m']:g}", lambda m: m["range_m"][1], ".2f"),
        row("positioning percentage error (mean, %)", f"{P['pct_error']}", lambda m: m["position_pct_of_range_mean"], ".3f"),
    ]
    return rows


def write_report_md(report: dict, path: str | Path) -> None:
    """Write :func:`report_md` of ``report`` to ``path``."""
    Path(path).write_text(report_md(report))


def report_md(report: dict) -> str:
    """The markdown report of an offline run's or the station's report dict: what it received
    (station), Table I per estimator, the front end against ground truth, Table II timings."""
    lines = [f"# nvbm: {Path(str(report.get('recording', ''))).name or 'live'}", ""]
    if "events" in report:  # an offline run (the station's live report has no event count)
        lines += [
            f"{report['duration_s']:.2f} s of recording, {report['events']:,} events, "
            f"{report['wall_s']:.1f} s wall ({(report.get('realtime_factor') or 0):.1f}x real time).",
            "",
        ]
    rm = report.get("rover_model")
    if isinstance(rm, dict):  # which rover model each part used (nvbm run --rover-model)
        parts = ", ".join(f"{k} {v}" for k, v in rm.items() if k != "model" and v is not None)
        lines += [f"Rover model: {rm.get('model')} ({parts}).", ""]
    st = report.get("station") or (report if "latency_ms" in report and "estimates" in report else None)
    if st:
        lines += ["## Received at the station", "", "| estimator | received / expected | latency p50 / p99 (ms) |",
                  "|---|---|---|"]
        for name, e in st.get("estimates", {}).items():
            lat = st.get("latency_ms", {}).get(name, {})
            lines.append(f"| {name} | {e.get('received')} / {e.get('expected')} | "
                         f"{_f(lat.get('p50'), '.2f')} / {_f(lat.get('p99'), '.2f')} |")
        lines.append("")
    if any(report.get(f"{n}_metrics", {}).get("n") for n in ("tdkf", "smoother", "batch")):
        lines += ["## Relative localization (Table I), after 1 s of convergence", ""] + table_i_rows(report) + [""]
    m = report.get("frontend_metrics")
    if m:
        lines += [
            "## Landmark identification and tracking",
            "",
            "| metric | this run | target |",
            "|---|---|---|",
            f"| identified (window, landmark in view) | {100 * m.get('identification_rate', float('nan')):.1f} % | >= 95 % |",
            f"| wrong identifications | {m.get('wrong_identifications', '–')} | 0 |",
            f"| max frequency error (Hz) | {_f(m.get('freq_error_max_hz'), '.2f')} | <= 3.21 (paper) |",
            f"| mean centroid error (px) | {_f(m.get('centroid_error_mean_px'), '.3f')} | <= 0.5 |",
            f"| mean LTKF track error (px) | {_f(m.get('track_error_mean_px'), '.3f')} | < centroid |",
            "",
        ]
    t = report.get("timing_ms", {})
    if t:
        lines += ["## Execution time per call (Table II)", "", "| block | paper (ms, Matlab) | this run mean (ms) | p99 (ms) |",
                  "|---|---|---|---|"]
        for label, (key, paper) in PAPER_TABLE_II.items():
            if key in t:
                lines.append(f"| {label} | {paper} | {t[key]['mean_ms']:.3f} | {t[key]['p99_ms']:.3f} |")
        for key, v in t.items():
            if key not in {k for k, _ in PAPER_TABLE_II.values()}:
                lines.append(f"| {key} | – | {v['mean_ms']:.3f} | {v['p99_ms']:.3f} |")
        lines.append("")
    return "\n".join(lines)
