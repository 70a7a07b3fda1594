"""PATH arguments of the log tools: segment files, or folders of them."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from gateway.core.errors import LogError
from gateway.mcaplog.layout import SEGMENT_GLOB


class BadPath(LogError):
    """A PATH argument that names nothing readable."""


def expand_paths(paths: Sequence[Path]) -> list[Path]:
    """Files as given, directories replaced by their seg-*.mcap files in name order."""
    out: list[Path] = []
    for path in paths:
        if path.is_dir():
            found = sorted(p for p in path.rglob(SEGMENT_GLOB) if p.is_file())
            if not found:
                raise BadPath(f"{path}: no {SEGMENT_GLOB} files in this directory")
            out.extend(found)
        elif path.exists():
            out.append(path)
        else:
            raise BadPath(f"{path}: no such file or directory")
    return out
