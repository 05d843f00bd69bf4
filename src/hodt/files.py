"""Atomic writes: every file hodt writes appears whole or not at all.

A writer fills ``NAME.tmp`` next to the target and renames it over the target; when the writer
fails (a full disk, a permission error, an interruption) the temporary file is removed and the
target keeps its previous contents, so the last good checkpoint stays valid.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def temporary_path(path: Path) -> Path:
    """Where the writer of ``path`` writes before the rename (``.tmp`` before the suffix, so that
    libraries that insist on a suffix, like ``np.savez``, keep it)."""
    path = Path(path)
    return path.with_name(f"{path.stem}.tmp{path.suffix}")


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yields a temporary path to write; on success it replaces ``path``, on failure it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        yield tmp
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(text: str, path: Path) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(data, path: Path) -> None:
    """JSON with two-space indentation; NaN is refused (a missing value is ``None``)."""
    write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", path)
