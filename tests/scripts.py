"""Running a research script as ``python research/NAME.py`` does, inside the test process."""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest


def run_as_main(script: Path, code: int = 0) -> None:
    """Run ``script`` as ``__main__`` (``sys.argv`` set by the caller); its exit code must be ``code``."""
    with pytest.raises(SystemExit) as stop:
        runpy.run_path(str(script), run_name="__main__")
    assert stop.value.code == code
