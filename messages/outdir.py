"""Output folders and files: one rule for everything nvbm writes.

- **A marker.** Every folder nvbm writes holds ``.nvbm``, JSON ``{"kind", "version", "created"}``
  (kind: ``"recording"``, ``"run"``, ``"demo"``, ``"station"``), so that a later command can tell
  an earlier nvbm output from a user's own folder (:func:`nvbm_kind`).
- **A non-empty output folder is refused** unless the command's ``--force`` is given, and
  ``--force`` replaces only a folder :func:`nvbm_kind` recognises -- never an arbitrary one
  (:func:`check_out_dir`).
- **Nothing is written in place.** A folder is built under a hidden temporary name beside it and
  renamed into place when complete (:class:`StagedDir`); a file likewise (:func:`atomic_path`,
  :func:`atomic_write`). A process that dies half-way leaves the earlier output (or nothing) under
  the final name, never a partial one that a later command would accept. Long-lived streams (the
  station's MCAP) write ``NAME.partial`` -- visible, readable up to the last complete chunk -- and
  rename it at a clean end (:func:`partial_path`).
- **Inputs and outputs never overlap** (:func:`check_disjoint`): an output that is an input, holds
  one or lies inside one is refused, symlinks and ``..`` resolved, before anything is written.

Only the contract layer is imported, so the station uses this module as the command line does.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import time
from pathlib import Path
from typing import IO, Iterable, Iterator

from .errors import NvbmError

__all__ = [
    "MARKER", "OutputError", "nvbm_kind", "read_marker", "write_marker", "check_out_dir", "check_disjoint",
    "check_parent_writable", "prepare_dir", "ensure_dir", "StagedDir", "atomic_path", "atomic_write",
    "partial_path",
]

#: The marker file in every folder nvbm writes.
MARKER = ".nvbm"

#: What the earlier releases (without the marker) wrote, by kind: the files a folder must hold
#: (``need``, one of each tuple) and the only names it may hold (``allow``; ``*.png`` for runs).
_RUN_FILES = frozenset({"nvbm.csv", "tracks.csv", "run.mcap", "tdkf.tum", "smoother.tum", "smoother_batch.tum",
                        "report.json", "report.md"})
_SIM_FILES = frozenset({"events.txt", "events.npz", "imu.txt", "groundtruth.txt", "rig.toml", "scenario.json",
                        "truth_projections.npz"})
_STATION_FILES = frozenset({"recording.mcap", "tdkf.tum", "smoother.tum", "report.json", "report.md"})


class OutputError(NvbmError):
    """An output path that nvbm may not write: a file where a folder belongs, a non-empty folder,
    an unwritable place, or an output that overlaps an input."""


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("nvbm")
    except Exception:  # not installed (a bare checkout on sys.path): the marker still says "nvbm"
        return "unknown"


def write_marker(folder: str | Path, kind: str) -> None:
    """Write ``folder/.nvbm`` saying nvbm wrote this folder as ``kind``."""
    body = {"kind": kind, "version": _version(), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    with atomic_write(Path(folder) / MARKER) as fh:
        fh.write(json.dumps(body) + "\n")


def read_marker(folder: str | Path) -> dict | None:
    """The marker's JSON, or None when there is none or it is not a marker nvbm wrote."""
    try:
        body = json.loads((Path(folder) / MARKER).read_text())
    except (OSError, ValueError):
        return None
    return body if isinstance(body, dict) and isinstance(body.get("kind"), str) else None


def _names(folder: Path) -> list[str]:
    try:
        return sorted(p.name for p in folder.iterdir())
    except OSError:
        return []


def _only(folder: Path, allowed: frozenset, png: bool = False) -> bool:
    """Every entry of ``folder`` is a regular file named in ``allowed`` (or a ``*.png``)."""
    for p in folder.iterdir():
        if not (p.is_file() and (p.name in allowed or (png and p.suffix == ".png"))):
            return False
    return True


def nvbm_kind(folder: str | Path) -> str | None:
    """What nvbm wrote ``folder`` as, or None when it is not (recognisably) an nvbm output.

    What counts:

    - a folder with a ``.nvbm`` marker (every folder this release writes): its ``kind``;
    - from the earlier releases, which wrote no marker, a folder holding nothing but their files:
      an offline run (``report.json`` and ``nvbm.csv``; the CSV, TUM, MCAP, report and PNG files)
      -> ``"run"``; a simulated recording (``rig.toml``, ``events.txt`` or ``events.npz`` and
      ``scenario.json``; the IMU, ground-truth and truth-projection files) -> ``"recording"``; a
      station's folder (``report.json`` and ``recording.mcap``; TUM and report files) ->
      ``"station"``; a demo (exactly ``recording/`` and ``run/``, each one of those) -> ``"demo"``.

    A recording converted by an earlier release (``rig.toml`` and events only) is not recognised:
    it cannot be told apart from a user's own recording folder.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return None
    marker = read_marker(folder)
    if marker is not None:
        return marker["kind"]
    try:
        names = set(_names(folder))
        if {"report.json", "nvbm.csv"} <= names and _only(folder, _RUN_FILES, png=True):
            return "run"
        if ({"rig.toml", "scenario.json"} <= names and names & {"events.txt", "events.npz"}
                and _only(folder, _SIM_FILES)):
            return "recording"
        if {"report.json", "recording.mcap"} <= names and _only(folder, _STATION_FILES):
            return "station"
        if names == {"recording", "run"} and nvbm_kind(folder / "recording") == "recording" \
                and nvbm_kind(folder / "run") == "run":
            return "demo"
    except OSError:
        return None
    return None


def _listing(names: list[str], n: int = 4) -> str:
    return ", ".join(names[:n]) + (f", ... ({len(names)} entries)" if len(names) > n else "")


def _resolve(path: Path) -> Path:
    return Path(os.path.realpath(path))


def check_out_dir(folder: str | Path, *, force: bool = False, flag: str = "--force") -> str | None:
    """Check that ``folder`` may be written as a command's output folder; returns the kind of the
    earlier nvbm output it replaces (with ``force``), None when it is new or empty.

    Raises:
        OutputError: ``folder`` is a file; it is the working directory or holds it; it is not
            empty and ``force`` is False; or ``force`` is True but nvbm did not write it
            (:func:`nvbm_kind`). The message names the folder, says why, and names ``flag``.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{folder}: is a file; expected a folder (a new path or an empty folder)")
    if not folder.is_dir():
        return None
    cwd = _resolve(Path.cwd())
    if cwd.is_relative_to(_resolve(folder)):
        raise OutputError(f"{folder}: is the working directory or holds it; expected an output folder beside "
                          "or below it")
    try:
        names = _names(folder) if os.access(folder, os.R_OK | os.X_OK) else None
    except OSError:
        names = None
    if names is None:
        raise OutputError(f"{folder}: cannot be listed (permission denied); expected a folder nvbm may read and write")
    if not names:
        return None
    kind = nvbm_kind(folder)
    if not force:
        what = (f"it holds an earlier nvbm {kind}: pass {flag} to replace it" if kind is not None else
                f"it is not an nvbm output, so {flag} would not replace it either")
        raise OutputError(f"{folder}: not empty ({_listing(names)}); expected a new or empty folder ({what})")
    if kind is None:
        raise OutputError(
            f"{folder}: {flag} replaces only a folder nvbm wrote (one with a {MARKER} marker, or an earlier "
            f"release's run, simulated recording, station or demo folder), and this one holds other files "
            f"({_listing(names)}); expected a new or empty folder")
    return kind


def check_parent_writable(path: str | Path) -> Path:
    """Create the parent folders of ``path`` and check that a file can be made there; returns the parent.

    Raises:
        OutputError: a component of the path is a file, or the place cannot be written.
    """
    path = Path(path)
    return _mkdirs(path.parent, path)


def _mkdirs(folder: Path, for_path: Path) -> Path:
    """Create ``folder`` (and its parents) and check it is writable; errors name ``for_path``."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocker = next((p for p in (folder, *folder.parents) if p.exists() and not p.is_dir()), folder)
        raise OutputError(f"{for_path}: cannot be created: {blocker} is a file, not a folder") from None
    except OSError as exc:
        raise OutputError(f"{for_path}: cannot create {folder} ({exc.strerror})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{for_path}: {folder} is not writable (permission denied)")
    return folder


def check_disjoint(inputs: Iterable[str | Path | None], outputs: Iterable[str | Path], *,
                   flag: str = "--force") -> None:
    """Refuse outputs that are, hold, or lie inside one of the ``inputs`` (paths resolved:
    symlinks, ``..``; the same file under another name too). ``None`` inputs are skipped.

    Raises:
        OutputError: naming both paths; ``flag`` never makes an input an output.
    """
    ins = [Path(p) for p in inputs if p is not None]
    for out in (Path(o) for o in outputs):
        ro = _resolve(out)
        for inp in ins:
            ri = _resolve(inp)
            same = ro == ri or (out.exists() and inp.exists() and os.path.samefile(out, inp))
            if same:
                why = "is the input"
            elif ri.is_relative_to(ro):
                why = "holds the input"
            elif ro.is_relative_to(ri) and inp.is_dir():
                why = "lies inside the input"
            else:
                continue
            raise OutputError(f"{out}: {why} {inp}; expected an output apart from the input "
                              f"({flag} never writes over an input)")


def _clear(folder: Path) -> None:
    for p in folder.iterdir():
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def prepare_dir(folder: str | Path, *, kind: str, force: bool = False, flag: str = "--force") -> Path:
    """Make ``folder`` an empty, marked output folder of ``kind`` now (for a folder whose parts are
    each written atomically, e.g. a demo's ``recording/`` and ``run/``): :func:`check_out_dir`, then
    clear an earlier nvbm output (with ``force``), create it and write the marker."""
    folder = Path(folder)
    if check_out_dir(folder, force=force, flag=flag) is not None:
        _clear(folder)
    _mkdirs(folder, folder)
    write_marker(folder, kind)
    return folder


def ensure_dir(folder: str | Path, *, kind: str) -> Path:
    """A folder that a long-lived writer (the station) adds its files to, replacing its own files
    of an earlier session: refused when it is a file or cannot be written; created and marked when
    it is new or empty (an existing folder keeps whatever marker it has)."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{folder}: is a file; expected a folder (a new path or an existing folder)")
    _mkdirs(folder, folder)
    if not _names(folder):
        write_marker(folder, kind)
    return folder


def _temp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.partial-{os.getpid()}-{secrets.token_hex(3)}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by another user
        return True
    return True


def _remove_dead_partials(final: Path) -> None:
    """Remove the temporary folders of ``final`` left by writers that were killed (their process
    is gone): a killed simulation leaves hundreds of MB there, which nothing would ever read."""
    for p in final.parent.glob(f".{final.name}.partial-*"):
        pid = p.name[len(final.name) + len(".partial-") + 1:].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)) and p.is_dir():
            shutil.rmtree(p, ignore_errors=True)


class StagedDir:
    """An output folder built under a temporary name beside ``final`` and renamed into place by
    :meth:`commit` (the earlier folder, when ``force`` allowed replacing it, is removed only then).
    Leaving the ``with`` block without :meth:`commit` removes the temporary folder.

    Checks happen in the constructor, before any work: :func:`check_out_dir` (``force``, ``flag``)
    and that the parent can be written.
    """

    def __init__(self, final: str | Path, *, kind: str, force: bool = False, flag: str = "--force"):
        final = Path(final)
        if final.is_symlink() and final.is_dir():  # write where the link points, keep the link
            final = _resolve(final)
        self.final, self.kind, self.force, self.flag = final, kind, force, flag
        self.replaces = check_out_dir(final, force=force, flag=flag)
        parent = check_parent_writable(final)
        _remove_dead_partials(final)
        self.path = _temp_name(final)
        try:
            self.path.mkdir()
        except OSError as exc:
            raise OutputError(f"{final}: cannot write in {parent} ({exc.strerror})") from None
        self.committed = False

    def commit(self) -> Path:
        """Mark the folder and rename it into place; returns the final path."""
        write_marker(self.path, self.kind)
        old = None
        try:
            if self.final.is_dir():
                if _names(self.final):
                    check_out_dir(self.final, force=self.force, flag=self.flag)  # unchanged since the start?
                    old = _temp_name(self.final)
                    os.rename(self.final, old)
                else:
                    os.rmdir(self.final)
            os.rename(self.path, self.final)
        except OutputError as exc:
            self.committed = True  # keep the complete output where it is
            raise OutputError(f"{exc} (this run's complete output is in {self.path})") from None
        except OSError as exc:
            self.committed = True
            raise OutputError(f"{self.final}: cannot rename the complete output into place ({exc.strerror}); "
                              f"it is in {self.path}") from None
        self.committed = True
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.final

    def discard(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> "StagedDir":
        return self

    def __exit__(self, *exc) -> None:
        if not self.committed:
            self.discard()


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write the whole file to; renamed onto ``path`` when the
    block ends normally, removed when it raises.

    Raises:
        OutputError: ``path`` is a folder, or its place cannot be written.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; expected a file path")
    tmp = _temp_name(path)
    try:
        yield tmp
        try:
            os.replace(tmp, path)
        except OSError as exc:
            raise OutputError(f"{path}: cannot be written ({exc.strerror})") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w") -> Iterator[IO]:
    """``open(path, mode)`` through :func:`atomic_path`: the file appears complete or not at all."""
    with atomic_path(path) as tmp:
        try:
            fh = open(tmp, mode)
        except OSError as exc:
            raise OutputError(f"{path}: cannot be written ({exc.strerror})") from None
        with fh:
            yield fh


def partial_path(path: str | Path) -> Path:
    """``NAME.partial`` for a long-lived writer of ``path``. One left by an earlier writer that
    died (its complete part is readable) is moved aside to ``STEM.K.SUFFIX.partial``, never lost."""
    path = Path(path)
    part = path.with_name(path.name + ".partial")
    if part.exists():
        k = 1
        while (aside := path.with_name(f"{path.stem}.{k}{path.suffix}.partial")).exists():
            k += 1
        os.rename(part, aside)
    return part
