"""Entry points (``python -m apps.<name>``); each chooses the backend, nothing here does."""
from __future__ import annotations

from pathlib import Path


def file_in_the_way(path, option: str = "--out", wanted: str = "a folder for the results") -> str | None:
    """The one-line error for an output folder ``path`` that exists as a file, else None: every app
    that writes a folder checks before any work (they used to fail with a traceback, some after
    minutes)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        return f"{option + ' ' if option else ''}{p} is a file, not {wanted}"
    return None
