"""Which build of the hot-path modules runs: compiled (Cython) or the pure source.

``setup.py`` compiles the modules of the 1 kHz cycle when it can and writes
``epneu_rt/_compiled.json`` (module -> sha256 of its ``.py`` and ``.pxd``) for
each extension that built. The compiled modules share C types (``Measurement``,
``Supervisor``, ...), so they run all together or not at all: the extensions
are used only when every one listed is there and its hash still matches the
source beside it. Otherwise - a source edited or checked out after the build,
a module whose optional build failed, or ``EPNEU_PURE_PYTHON=1`` - every hot
module is imported from its ``.py`` and :func:`status` says why. A stale
extension is never run, and the pure source is always a valid fallback (the
same numbers, bit for bit: tests/test_compiled.py; slower).

:func:`install` is called by ``epneu_rt/__init__.py`` and ``hal/__init__.py`` before
anything else of either package is imported. ``setup.py`` loads this file for
:func:`source_hash` alone, so that both sides hash the same way.
"""
from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import os
import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_PACKAGES = ("epneu_rt.", "hal.")
_MANIFEST = os.path.join(_ROOT, "epneu_rt", "_compiled.json")
PURE_ENV = "EPNEU_PURE_PYTHON"
_OFF = ("", "0", "false", "no", "off")


def _paths(fullname: str) -> tuple[str, str | None]:
    """(the module's .py, its extension file or None)."""
    base = os.path.join(_ROOT, *fullname.split("."))
    ext = next((base + s for s in importlib.machinery.EXTENSION_SUFFIXES if os.path.exists(base + s)), None)
    return base + ".py", ext


def pure_requested() -> bool:
    """``EPNEU_PURE_PYTHON`` set to anything but empty, 0, false, no, off."""
    return os.environ.get(PURE_ENV, "").strip().lower() not in _OFF


def source_hash(py_path: str) -> str:
    """sha256 of a module's .py and the .pxd beside it (what the manifest records)."""
    h = hashlib.sha256()
    for path in (py_path, py_path[:-3] + ".pxd"):
        if os.path.exists(path):
            with open(path, "rb") as fh:
                h.update(fh.read())
    return h.hexdigest()


class _Selector:
    """Meta-path finder: imports our modules' ``.py`` instead of their extensions unless the
    whole compiled set is valid."""

    def __init__(self):
        try:
            with open(_MANIFEST, encoding="utf-8") as fh:
                self.manifest = json.load(fh)
        except (OSError, ValueError):
            self.manifest = {}
        self.reason = self._why_not_compiled()
        self.compiled = self.reason is None
        self.modules: dict[str, str] = {}   # hot module imported -> "compiled" | "pure"

    def _why_not_compiled(self) -> str | None:
        if pure_requested():
            return f"{PURE_ENV} is set"
        if not self.manifest:
            return "no compiled build (installed without Cython or a C compiler?)"
        for name, digest in self.manifest.items():
            py, ext = _paths(name)
            if ext is None:
                return f"{name}: no extension file"
            if source_hash(py) != digest:
                return f"{name}: source changed since it was compiled (reinstall to rebuild)"
        return None

    def find_spec(self, fullname, path=None, target=None):
        if not fullname.startswith(_PACKAGES):
            return None
        if fullname in self.manifest:
            self.modules[fullname] = "compiled" if self.compiled else "pure"
        if self.compiled:
            return None  # the normal import prefers the extension
        py, ext = _paths(fullname)
        if ext is None or not os.path.exists(py):
            return None  # a plain module: the normal import finds the .py
        return importlib.util.spec_from_file_location(fullname, py)


_selector: _Selector | None = None


def install() -> None:
    """Put the selector first on sys.meta_path (once per process)."""
    global _selector
    if _selector is None:
        _selector = next((f for f in sys.meta_path if type(f).__name__ == "_Selector"), None) or _Selector()
        if _selector not in sys.meta_path:
            sys.meta_path.insert(0, _selector)


def compiled() -> bool:
    """True if the hot path runs from the compiled extensions."""
    return _selector.compiled


def status() -> dict:
    """For the run's summary: which build runs, why not compiled, the hot modules imported."""
    return {"compiled": _selector.compiled, "reason": _selector.reason,
            "modules": dict(sorted(_selector.modules.items()))}


def summary() -> str:
    """One line for the log."""
    if _selector.compiled:
        return f"hot path: compiled ({len(_selector.manifest)} modules, Cython)"
    return f"hot path: pure Python ({_selector.reason}); slower, same results"
