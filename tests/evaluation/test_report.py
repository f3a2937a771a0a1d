"""evaluation.report: report.md, this run beside the paper's Table I and Table II."""

from __future__ import annotations

from nvbm.evaluation import PAPER_TABLE_I, report_md, table_i_rows, write_report_md

POSE = {"n": 500, "position_max_axis_m": 0.00251, "position_mean_axis_m": 0.00071, "orientation_max_axis_deg": 0.19,
        "orientation_mean_axis_deg": 0.06, "range_m": [5.1, 6.88], "position_pct_of_range_mean": 0.0201}


def offline_report() -> dict:
    return {
        "recording": "/data/rec", "duration_s": 12.0, "events": 7_010_386, "wall_s": 150.0, "realtime_factor": 0.08,
        "tdkf_metrics": POSE, "smoother_metrics": {"n": 0},
        "frontend_metrics": {"identification_rate": 0.995, "wrong_identifications": 0, "freq_error_max_hz": 1.59,
                             "centroid_error_mean_px": 0.125, "track_error_mean_px": 0.096},
        "timing_ms": {"pnp": {"mean_ms": 0.2, "p99_ms": 0.5}, "smoother_update": {"mean_ms": 3.0, "p99_ms": 9.0}},
    }


def test_table_i_has_a_column_per_estimator_with_estimates():
    rows = table_i_rows(offline_report())
    assert rows[0] == "| metric | paper (Salah et al. 2022) | TDKF (filter) |"  # the smoother had none
    assert rows[2] == f"| max positioning error, per axis (m) | {PAPER_TABLE_I['max_pos_m']} | 0.0025 |"
    assert rows[6] == "| range (m) | 7 | 6.88 |"
    assert len(rows) == 2 + 6


def test_report_md_of_an_offline_run():
    text = report_md(offline_report())
    lines = text.splitlines()
    assert lines[0] == "# nvbm: rec"
    assert lines[2] == "12.00 s of recording, 7,010,386 events, 150.0 s wall (0.1x real time)."
    assert "## Relative localization (Table I), after 1 s of convergence" in lines
    assert "| identified (window, landmark in view) | 99.5 % | >= 95 % |" in lines
    assert "| PnP pose estimation | 0.97 | 0.200 | 0.500 |" in lines  # beside the paper's figure
    assert "| smoother_update | – | 3.000 | 9.000 |" in lines  # a block the paper has not
    assert "Received at the station" not in text


def test_report_md_of_the_station_and_the_file(tmp_path):
    rep = {"estimates": {"tdkf": {"received": 990, "expected": 1000}},
           "latency_ms": {"tdkf": {"p50": 1.4, "p99": 2.0}}, "tdkf_metrics": POSE}
    lines = report_md(rep).splitlines()
    assert lines[0] == "# nvbm: live"
    assert "| tdkf | 990 / 1000 | 1.40 / 2.00 |" in lines
    assert not any(line.startswith("## Landmark identification") for line in lines)  # no front end at the station
    write_report_md(rep, tmp_path / "report.md")
    assert (tmp_path / "report.md").read_text() == report_md(rep)
