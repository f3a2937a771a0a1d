"""nvbm as a user installs it: a wheel built from a clean copy of the tracked files, installed into a
fresh venv that cannot see this checkout, run from a temporary folder with relative paths (#14 item 9).

The venv borrows the dependencies from the running one: a ``.pth`` file holding the running venv's
site-packages folders puts them on ``sys.path``, and the ``.pth`` files of a folder added that way
are not processed -- the editable install's finder among them -- so ``import nvbm`` fails there
until the wheel is installed (checked). Slow (marked ``slow``): the installed package's numba
kernels compile afresh (its sources are new files), a few minutes on a busy 2-core host.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest

from .conftest import REPO

pytestmark = pytest.mark.slow

#: Build products and local state a clean copy must not carry (used only outside a git checkout).
_NOT_SOURCES = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", "out",
                                      ".pytest_cache")


def _clean_copy(dest: Path) -> Path:
    """The tracked files as they are in the work tree (``git ls-files``), nothing else: a stale
    ``build/`` or egg-info cannot leak old modules into the wheel."""
    r = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True)
    if r.returncode != 0:  # not a git checkout (an unpacked archive): the tree minus build products
        shutil.copytree(REPO, dest, ignore=_NOT_SOURCES)
        return dest
    for rel in filter(None, r.stdout.decode().split("\0")):
        src = REPO / rel
        if src.is_file():  # a tracked file deleted in the work tree is not part of it
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    return dest


def _env() -> dict:
    """The environment of a user's shell: nothing pointing at this checkout or the running venv."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV",
                                                            "PYTHONSTARTUP", "PYTHONSAFEPATH")}
    return env | {"PYTHONNOUSERSITE": "1"}


def _setuptools_new_enough() -> bool:
    try:
        import setuptools
    except ImportError:
        return False
    return int(setuptools.__version__.split(".")[0]) >= 77  # pyproject's build-system requirement


@dataclass(frozen=True)
class Installed:
    python: Path  # the fresh venv's interpreter
    bin: Path  # its scripts (nvbm)
    wheel: Path
    run: Path  # a scratch folder to run in
    site: Path  # the venv's site-packages
    src: Path  # the clean copy the wheel was built from


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory) -> Installed:
    """The wheel built from a clean copy and installed into a fresh venv."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = _clean_copy(tmp / "src")
    dist = tmp / "dist"
    build = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(dist), str(src)]
    if _setuptools_new_enough():  # else pip builds in an isolated env with setuptools from the index
        build.insert(5, "--no-build-isolation")
    r = subprocess.run(build, capture_output=True, text=True, timeout=600, cwd=tmp, env=_env())
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = dist.glob("nvbm-*.whl")

    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    sp = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip())
    deps = [p for p in site.getsitepackages() if Path(p).is_dir()]
    (sp / "_nvbm_test_deps.pth").write_text("".join(f"{p}\n" for p in deps))
    r = subprocess.run([str(py), "-c", "import nvbm"], capture_output=True, text=True, cwd=tmp, env=_env())
    assert r.returncode != 0 and "No module named 'nvbm'" in r.stderr, (
        "the fresh venv sees an nvbm before the wheel is installed (not an editable install here?)", r.stderr)
    r = subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "--ignore-installed", "--quiet",
                        str(whl)], capture_output=True, text=True, timeout=300, cwd=tmp, env=_env())
    assert r.returncode == 0, r.stderr[-3000:]
    run = tmp / "run"
    run.mkdir()
    return Installed(py, venv / "bin", whl, run, sp, src)


def test_the_wheel_holds_only_the_nvbm_package_built_from_the_sources(wheel_env):
    w = wheel_env
    names = zipfile.ZipFile(w.wheel).namelist()
    dist_info = "-".join(w.wheel.name.split("-")[:2]) + ".dist-info"
    assert {n.split("/", 1)[0] for n in names} == {"nvbm", dist_info}
    # every module in it is a source of the clean copy (the package-dir map: nvbm/messages/... <- messages/...)
    for n in (n for n in names if n.endswith(".py")):
        assert (w.src / n).is_file() or (w.src / n.removeprefix("nvbm/")).is_file(), f"{n}: not a source file"
    assert any(n.startswith("nvbm/deploy/") and n.endswith(".json5") for n in names)  # the Zenoh configs
    r = subprocess.run([str(w.python), "-c", "import nvbm, nvbm.nodes as d; print(nvbm.__file__); print(d.DEPLOY)"],
                       capture_output=True, text=True, cwd=w.run, env=_env(), check=True)
    mod, deploy = r.stdout.split()
    assert Path(mod).is_relative_to(w.site) and Path(deploy).is_relative_to(w.site)  # the installed copy
    # the deployment files from the install: `nvbm deploy-dir`, the netns script's configs and Python
    r = subprocess.run([str(w.bin / "nvbm"), "deploy-dir"], capture_output=True, text=True, cwd=w.run, env=_env(),
                       check=True)
    assert Path(r.stdout.strip()) == Path(deploy)
    env = {k: v for k, v in _env().items() if k != "NVBM_PYTHON"}
    r = subprocess.run(["bash", str(Path(deploy) / "netns" / "nvbm-netns.sh"), "where"], capture_output=True,
                       text=True, cwd=w.run, env=env, check=True)
    where = dict(item.split("=", 1) for item in r.stdout.split())
    assert Path(where["deploy"]).resolve() == Path(deploy), where
    assert os.path.realpath(os.path.dirname(where["python"])) == os.path.realpath(w.bin), where  # the venv's


def _snapshot(folder: Path) -> dict:
    return {p: p.stat().st_mtime_ns for p in folder.rglob("*")} if folder.is_dir() else {}


def test_nvbm_up_from_the_wheel_with_relative_paths(wheel_env):
    """`nvbm up tiny --out out/up` from a scratch folder: exit 0, estimates received, every output
    under the scratch folder, nothing written into the checkout."""
    run = wheel_env.run
    before = _snapshot(REPO / "out")
    r = subprocess.run([str(wheel_env.bin / "nvbm"), "up", "tiny", "--out", "out/up"], capture_output=True, text=True,
                       timeout=1200, cwd=run, env=_env())
    logs = run / "out" / "up" / "logs"
    tails = {f.name: f.read_text()[-1500:] for f in logs.glob("*.log")} if logs.is_dir() else {}
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-2000:], tails)
    up = run / "out" / "up"
    report = json.loads((up / "live" / "report.json").read_text())
    for name in ("tdkf", "smoother"):
        assert report["estimates"][name]["received"] > 0, (name, report["estimates"], tails)
    for f in ("recording/rig.toml", "live/tdkf.tum", "live/recording.mcap", "offline/report.json", "comparison.md"):
        assert (up / f).is_file(), f
    assert _snapshot(REPO / "out") == before  # the relative --out resolved in the scratch folder only


def test_nvbm_demo_from_the_wheel(wheel_env):
    run = wheel_env.run
    r = subprocess.run([str(wheel_env.bin / "nvbm"), "-q", "demo", "--out", "out/demo", "--duration", "2"],
                       capture_output=True, text=True, timeout=900, cwd=run, env=_env())
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-2000:])
    rows = [x for x in (run / "out" / "demo" / "run" / "tdkf.tum").read_text().splitlines() if x and x[0] != "#"]
    assert len(rows) > 100 and "Table I" in (run / "out" / "demo" / "run" / "report.md").read_text()
