"""TOML mechanics of the rig file: its text, the line of each key, typed access that fails with file:line [key].

tomllib gives values but no lines; :func:`toml_key_lines` scans the text for them so that every
error of :mod:`nvbm.messages.rig` names the line (``rig.toml:14 [camera.fx]: ...``).
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from .errors import RigError, where

_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.\-\s]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-]+(?:\s*\.\s*[A-Za-z0-9_\-]+)*)\s*=(.*)$")


def _bracket_depth(value: str) -> int:
    """Net ``[``/``{`` opened by a TOML value fragment (strings and comments skipped)."""
    depth, quote, i = 0, "", 0
    while i < len(value):
        c = value[i]
        if quote:
            if c == "\\" and quote == '"':
                i += 1
            elif c == quote:
                quote = ""
        elif c in "\"'":
            quote = c
        elif c == "#":
            break
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
        i += 1
    return depth


def toml_key_lines(text: str) -> dict[str, int]:
    """1-based line of every table and key of a TOML text, by dotted name.

    Tables are ``camera``, arrays of tables ``landmark`` (their first entry) and their entries
    ``landmark[0]``, keys ``camera.fx`` or
    ``landmark[2].frequency_hz``. Values spanning lines (matrices) are skipped over. A layout
    this scanner does not follow (multi-line strings, quoted keys) only loses lines, never
    misplaces one: the name is then absent.
    """
    lines: dict[str, int] = {}
    table, counts, depth = "", {}, 0
    for number, raw in enumerate(text.split("\n"), start=1):  # tomllib's lines: "\n" only
        if depth > 0:  # inside a value continued from an earlier line
            depth += _bracket_depth(raw)
            continue
        m = _HEADER.match(raw)
        if m:
            name = re.sub(r"\s*\.\s*", ".", m.group(2).strip())
            if m.group(1) == "[[":
                lines.setdefault(name, number)  # the array: its first entry
                k = counts.get(name, 0)
                counts[name] = k + 1
                name = f"{name}[{k}]"
            table = name
            lines.setdefault(table, number)
            continue
        m = _KEY.match(raw)
        if m:
            key = re.sub(r"\s*\.\s*", ".", m.group(1))
            lines.setdefault(f"{table}.{key}" if table else key, number)
            depth = max(_bracket_depth(m.group(2)), 0)
    return lines


class TomlChecker:
    """Typed access to a parsed TOML table, raising RigError with file, line and key."""

    def __init__(self, path: str, text: str | None = None):
        self.path = path
        self.text = text
        self._lines: dict[str, int] | None = None

    def line_of(self, key: str) -> int | None:
        """The line of ``key`` in the text, else of the nearest enclosing table (None without text)."""
        if self.text is None:
            return None
        if self._lines is None:
            self._lines = toml_key_lines(self.text)
        while key:
            if key in self._lines:
                return self._lines[key]
            key = key[: key.rindex("[")] if key.endswith("]") else key.rpartition(".")[0]
        return None

    def fail(self, key: str, msg: str) -> RigError:
        return RigError(f"{where(self.path, self.line_of(key), key)}: {msg}")

    def keys(self, table: Any, name: str, allowed: set[str], required: set[str]) -> dict:
        if not isinstance(table, dict):
            raise self.fail(name, f"expected a table, got {type(table).__name__}")
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise self.fail(
                f"{name}.{unknown[0]}", f"unknown key (allowed: {', '.join(sorted(allowed))})"
            )
        missing = sorted(required - set(table))
        if missing:
            raise self.fail(f"{name}.{missing[0]}", "missing required key")
        return table

    def number(self, table: dict, name: str, key: str, *, positive=False, nonneg=False) -> float:
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(f"{name}.{key}", f"expected a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.fail(f"{name}.{key}", f"expected a finite number, got {v!r}")
        if positive and v <= 0:
            raise self.fail(f"{name}.{key}", f"expected a number > 0, got {v!r}")
        if nonneg and v < 0:
            raise self.fail(f"{name}.{key}", f"expected a number >= 0, got {v!r}")
        return v

    def integer(self, table: dict, name: str, key: str, *, positive=False) -> int:
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(f"{name}.{key}", f"expected an integer, got {v!r}")
        if positive and v <= 0:
            raise self.fail(f"{name}.{key}", f"expected an integer > 0, got {v!r}")
        return v

    def array(self, table: dict, name: str, key: str, shape: tuple[int, ...]) -> np.ndarray:
        v = table[key]
        try:
            a = np.array(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(f"{name}.{key}", f"expected numbers of shape {shape}, got {v!r}") from None
        if a.shape != shape or any(isinstance(x, bool) for x in np.ravel(np.array(v, dtype=object))):
            raise self.fail(f"{name}.{key}", f"expected numbers of shape {shape}, got {v!r}")
        if not np.all(np.isfinite(a)):
            raise self.fail(f"{name}.{key}", f"expected finite numbers, got {v!r}")
        return a


def read_text_file(path: Path, what: str) -> str:
    """The UTF-8 text of ``path`` (a leading byte-order mark dropped), or RigError saying why not."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise RigError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise RigError(
            f"{where(path, line)}: byte {data[exc.start]:#04x} is not UTF-8 text; expected a UTF-8 {what} file "
            "(is it binary, or saved as Latin-1?)"
        ) from None


_TOML_AT = re.compile(r"\s*\(at line (\d+), column (\d+)\)\s*$")


def toml_error(path: Path, exc: tomllib.TOMLDecodeError) -> str:
    """``file:line: not valid TOML: what (column c)`` from tomllib's ``what (at line l, column c)``."""
    msg = str(exc)
    m = _TOML_AT.search(msg)
    if m is None:
        return f"{path}: not valid TOML: {msg}"
    return f"{where(path, int(m.group(1)))}: not valid TOML: {msg[: m.start()]} (column {m.group(2)})"
