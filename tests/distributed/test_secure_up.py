"""``nvbm up --secure`` (issue 18): the same estimates as the plain run, its throwaway PKI private
(0700 folder, 0600 keys) and nowhere in the recordings or the logs."""

from __future__ import annotations

import json
import os
import stat

from nvbm.up import PKI_DIR, cmd_up


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_secure_run_equals_the_plain_run(square3, tmp_path):
    runs = {}
    for name, secure in (("plain", False), ("secure", True)):
        out = tmp_path / name
        rc = cmd_up(str(square3), out, rate=1.0, estimators="tdkf", offline=False, timeout_s=240, secure=secure)
        assert rc == 0, (out / "logs" / "backend.log").read_text()[-2000:]
        runs[name] = json.loads((out / "live" / "report.json").read_text())
    plain, sec = runs["plain"]["estimates"]["tdkf"], runs["secure"]["estimates"]["tdkf"]
    assert sec["ratio"] >= 0.95 and sec["received"] >= 0.95 * plain["received"], (sec, plain)
    # Two live runs are never identical: the back end fuses a sample's tracks only if they come within
    # its hold (20 ms) and the front end's LTKF takes the back end's pose whenever it arrives. Four runs
    # here: 1.41-1.50 mm mean (0-11 of 600 samples' tracks missed their hold), plain and secure mixed.
    # So: the tracks that missed stay few in both, and TLS costs at most 10 % on the mean error.
    missed = {k: r["nodes"]["backend/rover"]["tracks_missing"] for k, r in runs.items()}
    assert all(m <= 0.05 * plain["received"] for m in missed.values()), missed
    e_plain = runs["plain"]["tdkf_metrics"]["position_error_norm_mean_m"]
    e_sec = runs["secure"]["tdkf_metrics"]["position_error_norm_mean_m"]
    assert e_sec <= 1.10 * e_plain, (e_sec, e_plain, missed)
    assert all(v == 0 for v in runs["secure"]["rx_errors"].values())
    out = tmp_path / "secure"
    pki = out / PKI_DIR
    assert "links: TLS" in (out / "comparison.md").read_text()
    assert not (tmp_path / "plain" / PKI_DIR).exists()
    assert _mode(pki) == 0o700 and all(_mode(p.parent) == 0o700 for p in pki.rglob("*.key"))
    keys = sorted(pki.rglob("*.key"))
    assert len(keys) == 5 and all(_mode(k) == 0o600 for k in keys)  # the CA and the 4 nodes' certificates
    secrets = [k.read_bytes().splitlines()[1] for k in keys]  # a line of each key's base64 body
    for f in out.rglob("*"):
        if f.is_file() and pki not in f.parents:
            data = f.read_bytes()
            assert b"PRIVATE KEY" not in data and not any(s in data for s in secrets), f
