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

:func:`install` is called by ``epneu_rt/__init__.py`` (every entry point and test imports
``epneu_rt`` first; ``hal`` imports nothing of ``epneu_rt``). The decision is lazy: the
sources are hashed once, when the first hot module is imported, so a process that imports
none (the MCAP writer) pays nothing. A hot module imported before the selector was put in
place (``import hal.base`` before ``import epneu_rt``) is checked then, and a mismatch with
the decision is refused with an ImportError rather than run mixed. ``setup.py`` loads this
file for :func:`source_hash` alone, so that both sides hash the same way. Why this and not
a build-time-only choice: docs/architecture.md.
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
        self._decided = False
        self.reason: str | None = None
        self.compiled = False
        self.modules: dict[str, str] = {}   # hot module imported -> "compiled" | "pure"

    def decide(self) -> None:
        """Hash the sources against the manifest, once per process."""
        if not self._decided:
            self.reason = self._why_not_compiled()
            self.compiled = self.reason is None
            self._decided = True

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
        if not self._decided and (fullname in self.manifest or not self.manifest):
            self.decide()
        if not self._decided:
            return None   # a plain module of ours, before any hot one: the normal import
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
        _check_already_imported(_selector)


def _check_already_imported(sel: "_Selector") -> None:
    """A hot module imported before the selector (``import hal`` first) must match its choice."""
    early = [n for n in sel.manifest if n in sys.modules]
    if not early:
        return
    sel.decide()
    for name in early:
        is_ext = str(getattr(sys.modules[name], "__file__", "")).endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES))
        if is_ext != sel.compiled:
            raise ImportError(f"{name} was imported ({'compiled' if is_ext else 'pure'}) before epneu_rt chose "
                              f"the {'compiled' if sel.compiled else 'pure'} build ({sel.reason or 'valid build'}); "
                              "import epneu_rt first")
        sel.modules[name] = "compiled" if is_ext else "pure"


def compiled() -> bool:
    """True if the hot path runs from the compiled extensions."""
    _selector.decide()
    return _selector.compiled


def status() -> dict:
    """For the run's summary: which build runs, why not compiled, the hot modules imported."""
    _selector.decide()
    return {"compiled": _selector.compiled, "reason": _selector.reason,
            "modules": dict(sorted(_selector.modules.items()))}


def summary() -> str:
    """One line for the log."""
    _selector.decide()
    if _selector.compiled:
        return f"hot path: compiled ({len(_selector.manifest)} modules, Cython)"
    return f"hot path: pure Python ({_selector.reason}); slower, same results"
