"""The names of a rotated log's files (``record.rotate_mb`` / ``rotate_s``)."""
from __future__ import annotations

import os

__all__ = ["rotated_name"]


def rotated_name(path: str, index: int) -> str:
    """Name of file ``index`` of a rotated set: 0 -> ``run.mcap``, 1 -> ``run.001.mcap``..."""
    if index == 0:
        return path
    stem, ext = os.path.splitext(path)
    return f"{stem}.{index:03d}{ext or '.mcap'}"
