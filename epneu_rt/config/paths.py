"""Files the configuration names: resolved against the configuration file's folder."""
from __future__ import annotations

import os
from collections.abc import Mapping

from hal import locate_dbc


def _resolve(base_dir: str | None, path: str) -> str:
    if os.path.isabs(path):
        return path
    for base in (base_dir, os.getcwd()):
        if base and os.path.exists(os.path.join(base, path)):
            return os.path.join(base, path)
    return path


def resolve_path(cfg: Mapping, path: str) -> str:
    """A file named in the configuration: absolute; else the first that exists of next to the
    config file, the working directory; else ``path`` unchanged."""
    return _resolve(cfg.get("_base_dir"), path)


def dbc_path(cfg: Mapping) -> str:
    """``can.dbc`` resolved: as :func:`resolve_path`; a name not found there whose file name
    is the shipped layout's (``epneu.dbc``) is the copy shipped inside the package."""
    return locate_dbc(resolve_path(cfg, cfg["can"]["dbc"]))
