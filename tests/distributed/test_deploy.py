"""The deployment files work from an install as from a checkout: ``nvbm deploy-dir`` prints the packaged
folder, the systemd units find the Zenoh configs through it, the netns script beside its configs and
the Python that imports this very package. Nothing here needs root or starts a node."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from nvbm.cli import main
from nvbm.nodes import DEPLOY

UNITS = sorted((DEPLOY / "systemd").glob("*.service"))


def test_deploy_dir_prints_the_packaged_folder(capsys):
    assert main(["deploy-dir"]) == 0
    out = Path(capsys.readouterr().out.strip())
    assert out == DEPLOY
    assert {"uav.json5", "rover.json5", "ground.json5"} <= {p.name for p in out.iterdir()}
    assert (out / "netns" / "nvbm-netns.sh").is_file() and len(UNITS) == 5


def test_the_units_use_the_installed_command_and_its_configs():
    """No unit refers to a source checkout: each runs "$NVBM" (the installed command) with a config
    from `nvbm deploy-dir`, and every config it names exists there."""
    for unit in UNITS:
        text = unit.read_text()
        assert "NVBM_HOME" not in text and "/deploy/" not in text, unit.name
        assert re.search(r"^Environment=NVBM=/\S+/nvbm$", text, re.M), unit.name
        start = next(line for line in text.splitlines() if line.startswith("ExecStart="))
        assert start.startswith("ExecStart=/bin/sh -c 'exec \"$NVBM\" "), start
        for name in re.findall(r'"\$\("\$NVBM" deploy-dir\)/([\w.]+)"', start):
            assert (DEPLOY / name).is_file(), (unit.name, name)
        assert "deploy-dir" in start or "--zenoh" not in start, start


def test_the_units_command_line_resolves_the_config_in_a_shell(tmp_path):
    """The ExecStart line as sh runs it, with "$NVBM" this venv's nvbm and the node replaced by echo."""
    nvbm = Path(sys.executable).with_name("nvbm")
    start = (DEPLOY / "systemd" / "nvbm-backend.service").read_text().split("ExecStart=/bin/sh -c '", 1)[1]
    script = start.split("'\n", 1)[0].replace('exec "$NVBM" backend', "echo")
    r = subprocess.run(["sh", "-c", script], env=dict(os.environ, NVBM=str(nvbm), NVBM_RIG="rig.toml"),
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[:2] == ["--zenoh", str(DEPLOY / "rover.json5")], r.stdout


def test_the_netns_script_finds_its_configs_and_this_python(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NVBM_PYTHON"}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    r = subprocess.run(["bash", str(DEPLOY / "netns" / "nvbm-netns.sh"), "where"], env=env, capture_output=True,
                       text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    where = dict(item.split("=", 1) for item in r.stdout.split())
    assert Path(where["deploy"]) == DEPLOY
    r = subprocess.run([where["python"], "-c", "import nvbm.nodes as d; print(d.DEPLOY)"], capture_output=True,
                       text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0 and Path(r.stdout.strip()) == DEPLOY, (where, r.stderr)
