"""Fixtures of the multi-process tests: small simulated recordings and a process cluster helper."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def square3(tmp_path_factory) -> Path:
    """3 s of paper-square (seed 1): ~1.6 M events, 600 IMU samples, ground truth."""
    from nvbm.sim.generate import run_sim

    return Path(run_sim("paper-square", tmp_path_factory.mktemp("rec") / "square3", seed=1, duration_s=3.0,
                        fmt="npz", progress=False))


@pytest.fixture(scope="session")
def square_long(tmp_path_factory) -> Path:
    """10 s of paper-square (seed 2) for the fault tests."""
    from nvbm.sim.generate import run_sim

    return Path(run_sim("paper-square", tmp_path_factory.mktemp("rec") / "square10", seed=2, duration_s=10.0,
                        fmt="npz", progress=False))


def free_port() -> int:
    from nvbm.up import free_port as fp

    return fp()


class Cluster:
    """Start nodes as processes (optionally inside network namespaces); always stops them all."""

    def __init__(self, out: Path):
        self.out = out
        (out / "logs").mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self._files = []
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")

    def start(self, name: str, role: str, *args: str, netns: str | None = None) -> subprocess.Popen:
        argv = [sys.executable, "-m", "nvbm.distributed", role, *args]
        if netns is not None:
            argv = ["ip", "netns", "exec", netns, *argv]
        f = open(self.out / "logs" / f"{name}.log", "a")
        self._files.append(f)
        p = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, env=self.env,
                             stdin=subprocess.DEVNULL)
        self.procs[name] = p
        return p

    def stop(self, name: str, sig: int = signal.SIGINT, timeout_s: float = 15.0) -> int:
        p = self.procs[name]
        if p.poll() is None:
            p.send_signal(sig)
        try:
            return p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            pytest.fail(f"{name} did not stop within {timeout_s} s after signal {sig}")

    def start_nodes(self, rec: Path, hub: str, local: str, *frontend_args: str) -> None:
        """Back end (the router on ``hub``, TDKF), station and front end (its local bus ``local``) of
        ``rec``'s rig, without a player: so that a test can choose what comes on the local bus."""
        rig = str(rec / "rig.toml")
        self.start("backend", "backend", "--rig", rig, "--mode", "router", "--listen", hub, "--estimators", "tdkf",
                   "--no-shm")
        wait_port(hub)
        self.start("station", "station", "--out", str(self.out / "station"), "--mode", "client", "--connect", hub,
                   "--view", "none", "--no-shm")
        self.start("frontend", "frontend", "--rig", rig, "--mode", "client", "--connect", hub, "--local", local,
                   "--no-shm", *frontend_args)

    def wait(self, name: str, timeout_s: float) -> int:
        try:
            return self.procs[name].wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{name} did not finish within {timeout_s} s")

    def wait_log(self, name: str, text: str, timeout_s: float = 60.0) -> None:
        t_end = time.monotonic() + timeout_s
        while text not in self.log(name):
            if time.monotonic() > t_end or self.procs[name].poll() is not None:
                pytest.fail(f"{name}: no {text!r} within {timeout_s} s:\n{self.log(name)[-2000:]}")
            time.sleep(0.05)

    def log(self, name: str) -> str:
        return (self.out / "logs" / f"{name}.log").read_text()

    def last_json(self, name: str) -> dict:
        """The summary line a node prints when it exits."""
        for line in reversed(self.log(name).splitlines()):
            if line.startswith("{"):
                return json.loads(line)
        raise AssertionError(f"{name} printed no summary:\n{self.log(name)[-3000:]}")

    def close(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        t_end = time.monotonic() + 10
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in self._files:
            f.close()


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path)
    yield c
    c.close()


def wait_port(endpoint: str, timeout_s: float = 30.0) -> None:
    from nvbm.up import wait_port as wp

    wp(endpoint, timeout_s)


def position_errors(report_dir: Path, rec: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(t, |p_est - p_gt| m) of a station's TUM output against the recording's ground truth."""
    from nvbm.messages.outputs import read_tum
    from nvbm.messages.recording import open_recording
    from nvbm.evaluation.metrics import PoseInterpolator

    est = read_tum(report_dir / f"{name}.tum")
    gt = open_recording(rec).groundtruth()
    interp = PoseInterpolator.from_poses(gt)
    est = est[interp.covers(est["t"])]
    _R, p = interp(est["t"])
    e = np.linalg.norm(np.stack([est["px"], est["py"], est["pz"]], -1) - p, axis=1)
    return est["t"], e


def have_netns() -> str | None:
    """None when the namespace tests can run here, else why not."""
    if os.geteuid() != 0:
        return "needs root (network namespaces)"
    if shutil.which("ip") is None:
        return "needs iproute2 (`ip`)"
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns` does not work here: {r.stderr.strip()}"
    return None
