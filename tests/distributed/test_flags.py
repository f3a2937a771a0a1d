"""Bad numeric and list flags of the node commands and ``nvbm up``: one line ``nvbm: error: ...`` naming
the flag, exit 2, before a recording is read, a session opened, a scenario simulated or a process started."""

from __future__ import annotations

import subprocess
import sys

import pytest

import nvbm.flags as f
import nvbm.nodes
import nvbm.up
from cli_checks import one_error_line
from nvbm.cli import main

REC = "rec-that-is-never-read"

CASES = [
    # (argv, the flag the message names)
    *[(["play", REC, "--rate", v], "--rate") for v in ("0", "-1", "nan", "inf")],
    *[(["play", REC, "--wait-s", v], "--wait-s") for v in ("-1", "nan", "inf")],
    (["play", REC, "--wait-for", "frontend,fronted"], "--wait-for"),
    *[(["play", REC, "--loop-s", v], "--loop-s") for v in ("0", "-3", "nan")],
    *[(["play", REC, "--realtime", v], "--realtime") for v in ("100", "-1")],
    *[(["frontend", "--rig", "r.toml", "--stale-s", v], "--stale-s") for v in ("0", "-1", "nan")],
    *[(["frontend", "--rig", "r.toml", "--sync-s", v], "--sync-s") for v in ("-0.01", "nan", "inf")],
    *[(["backend", "--rig", "r.toml", "--estimators", v], "--estimators") for v in ("bogus", "", "tdkf,batch")],
    *[(["up", REC, "--out", "OUT", "--rate", v], "--rate") for v in ("0", "-1", "nan")],
    *[(["up", "tiny", "--out", "OUT", "--duration", v], "--duration") for v in ("0", "-2", "nan")],
    (["up", "tiny", "--out", "OUT", "--seed", "-1"], "--seed"),
    *[(["up", REC, "--out", "OUT", "--estimators", v], "--estimators") for v in ("smoother", "bogus", ",")],
    *[(["up", REC, "--out", "OUT", "--realtime", v], "--realtime") for v in ("150", "-1")],
    (["up", REC, "--out", "OUT", "--smoother-realtime", "150"], "--smoother-realtime"),
    (["up", REC, "--out", "OUT", "--nice", "smoothr=5"], "--nice"),
    *[(["up", REC, "--out", "OUT", "--loop-s", v], "--loop-s") for v in ("0", "-5", "inf")],
]


@pytest.mark.parametrize("argv,flag", CASES, ids=[" ".join(a[:1] + a[-2:]) for a, _f in CASES])
def test_a_bad_flag_is_one_error_line_before_anything_starts(argv, flag, tmp_path, capsys, nothing_may_start):
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    assert main(argv) == 2
    err = one_error_line(capsys, f"{flag} ")
    assert "expected" in err or "must" in err, err
    assert not (tmp_path / "out").exists()  # nvbm up made nothing


def test_the_entry_points_print_the_one_line(tmp_path):
    """Through the real entry points (`nvbm` and the nodes' `python -m nvbm.distributed`), in a process."""
    for mod in ("nvbm.cli", "nvbm.distributed"):
        r = subprocess.run([sys.executable, "-m", mod, "up" if mod == "nvbm.cli" else "play", REC, "--rate", "0",
                            *(["--out", str(tmp_path / "up")] if mod == "nvbm.cli" else [])],
                           capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert r.returncode == 2, (mod, r.stderr)
        assert r.stderr.strip() == "nvbm: error: --rate 0: expected a finite speed factor (x real time) > 0", mod
    assert not (tmp_path / "up").exists()


def test_the_checks_accept_the_edges():
    f.check_seconds("--sync-s", 0.0, zero=True)  # 0: do not wait
    f.check_seconds("--duration", None)  # the default
    f.check_realtime("--realtime", 0)
    f.check_realtime("--realtime", 99)
    assert f.parse_estimators(" tdkf , smoother") == ("tdkf", "smoother")
    assert f.parse_roles("") == () and f.parse_roles("frontend,station") == ("frontend", "station")


def test_up_fails_when_an_estimator_delivered_nothing():
    """nvbm up's exit status: an estimator with no estimate at the station is a failed run."""
    rep = {"estimates": {"tdkf": {"received": 76, "expected": 76}, "smoother": {"received": 0, "expected": 0}}}
    assert nvbm.up.silent_estimators(rep, ["tdkf", "smoother"]) == ["smoother"]
    assert nvbm.up.silent_estimators({"estimates": {}}, ["tdkf"]) == ["tdkf"]  # the cold start's report
    assert nvbm.up.silent_estimators(rep, ["tdkf"]) == []
