"""Append-only JSON-lines logs that survive an interrupted run."""

from __future__ import annotations

from pathlib import Path
from typing import TextIO


def open_appending(path: str | Path) -> TextIO:
    """Open ``path`` to append lines, first cutting off a torn last line (no newline).

    A run killed mid-write leaves half a line; appending after it would glue the next line
    onto it, and a reader would lose both.
    """
    path = Path(path)
    if path.is_file():
        data = path.read_bytes()
        end = data.rfind(b'\n') + 1
        if end < len(data):
            with path.open('r+b') as stream:
                stream.truncate(end)
    return path.open('a')
