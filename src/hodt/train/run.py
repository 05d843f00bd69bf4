"""What every training run (pretraining, fine-tuning) shares: its folder, opened for a new run or a
``--resume`` of the same one; config.json, the run's identity; metrics.jsonl, one row per epoch or
iteration; summary.json; learning_curve.png."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from rich.console import Console

from hodt import checkpoint
from hodt.errors import UserError
from hodt.figures import learning_curve
from hodt.files import write_json, write_text


def computation() -> dict:
    """How this process computes, recorded in config.json: another thread count or other CPU
    kernels sum in another order, so a resume checks them."""
    return {"torch_threads": checkpoint.torch_threads(), "cpu_capability": checkpoint.cpu_capability()}


def open_run(
    run_dir: Path,
    identity: dict,
    resume: bool,
    console: Console,
    *,
    resumable: Callable[[dict], dict],
    differs: str,
    counter: str,
    allow_thread_change: bool,
    refuse_checkpoint: Callable[[dict], None] | None = None,
    rewrite_identity: bool = False,
) -> dict | None:
    """The checkpoint a ``resume`` continues from (None for a new run). Refused: a start over a run,
    a resume with no checkpoint, a resume of another run (``resumable`` of the saved identity and of
    ``identity`` differ; ``differs`` names what), a resume on another thread count (unless
    ``allow_thread_change``), a checkpoint ``refuse_checkpoint`` refuses, and a metrics.jsonl that
    is not rows counted by ``counter``. Every refusal comes before the warning that a resume
    computes differently and before anything is written. config.json is ``identity``, written for
    a new run and, with ``rewrite_identity``, for a resume too."""
    checkpoint_path = checkpoint.check_run_folder(run_dir, resume)
    state = None
    if resume:
        saved = checkpoint.read_identity(run_dir)
        checkpoint.refuse_changed_resume(run_dir, resumable(saved), resumable(identity), differs)
        checkpoint.refuse_thread_change(run_dir, saved, allow_thread_change)
        state = checkpoint.load(checkpoint_path)
        if refuse_checkpoint is not None:
            refuse_checkpoint(state)
        _metric_rows(run_dir / "metrics.jsonl", counter)
        checkpoint.warn_compute_change(run_dir, saved, console)
    if state is None or rewrite_identity:
        write_json(identity, run_dir / "config.json")
    return state


def kept_metrics(run_dir: Path, counter: str, first: int) -> list[dict]:
    """The rows of metrics.jsonl whose ``counter`` ("epoch", "iteration") is below ``first``, the
    first one this process runs; the file is rewritten to hold just those, since a resumed run
    replays every row after its checkpoint."""
    path = run_dir / "metrics.jsonl"
    rows = [row for row in _metric_rows(path, counter) if row[counter] < first] if first > 1 else []
    write_text("".join(json.dumps(row) + "\n" for row in rows), path)
    return rows


def _metric_rows(path: Path, counter: str) -> list[dict]:
    """Every row of a metrics.jsonl; a line that is not one (JSON with its ``counter`` and
    ``wall_seconds``) is a one-line ``UserError`` naming the file and the line."""
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError:
            row = None
        if not isinstance(row, dict) or not isinstance(row.get(counter), int) or "wall_seconds" not in row:
            raise UserError(f"{path} line {number} is not a metrics row (JSON with its {counter} and "
                            "wall_seconds); the run folder is damaged: start the run again in another --out")
        rows.append(row)
    return rows


def wall_clock_origin(rows: list[dict]) -> float:
    """The ``time.perf_counter`` reading the run's ``wall_seconds`` count from: a resumed run goes on
    from its last kept row's."""
    return time.perf_counter() - (rows[-1]["wall_seconds"] if rows else 0.0)


def plot_learning_curve(
    run_dir: Path,
    rows: list[dict],
    dataset_return: float | None,
    title: str,
    x_label: str,
    exploratory_key: str | None = None,
    selected: float | None = None,
) -> None:
    """learning_curve.png of ``rows`` (``hodt.figures.learning_curve``)."""
    path = run_dir / "learning_curve.png"
    learning_curve(
        rows,
        dataset_return,
        path,
        title=title,
        x_label=x_label,
        exploratory_key=exploratory_key,
        selected=selected,
    )


def write_summary(run_dir: Path, summary: dict) -> None:
    write_json(summary, run_dir / "summary.json")
