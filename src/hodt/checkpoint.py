"""Atomic, pickle-free checkpoints: tensors and plain Python only, read with weights_only=True."""

from __future__ import annotations

from pathlib import Path

import torch

from hodt.errors import UserError
from hodt.files import atomic_path


def save(state: dict, path: Path) -> None:
    with atomic_path(Path(path)) as tmp:
        torch.save(state, tmp)


def load(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # any unreadable file is the same user-facing problem
        kind = type(error).__name__
        raise UserError(f"checkpoint {path} is not a readable hodt checkpoint ({kind})") from None


def check_run_folder(run_dir: Path, resume: bool) -> Path:
    """The checkpoint path of a training run folder, after refusing a start over an existing run
    and a ``--resume`` with nothing to resume."""
    path = Path(run_dir) / "checkpoint.pt"
    if path.exists() and not resume:
        raise UserError(f"run folder {run_dir} already holds a run; pass --resume or choose another --out")
    if resume and not path.exists():
        raise UserError(f"--resume: no checkpoint in {run_dir}")
    return path
