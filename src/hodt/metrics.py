"""A training run's metrics: one JSON line per row in ``metrics.jsonl``, and optionally TensorBoard.

``metrics.jsonl`` is the record every tool of hodt reads (figures, reports, resume). TensorBoard
is a view beside it for a user watching a long run: with ``tensorboard=True`` every numeric field
of a row becomes a scalar in ``run_dir/tensorboard/``, at the row's ``iteration`` (fine-tuning)
or ``epoch`` (pretraining). TensorBoard is an optional extra, imported only when asked for.
"""

from __future__ import annotations

import json
import numbers
from pathlib import Path

from hodt.errors import UserError

MISSING_TENSORBOARD = "--tensorboard needs the tensorboard extra: uv sync --extra tensorboard"


def _writer(folder: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as error:  # torch raises ImportError itself when tensorboard is absent
        raise UserError(MISSING_TENSORBOARD) from error
    return SummaryWriter(log_dir=str(folder))


def _step(row: dict) -> int:
    for key in ("iteration", "epoch"):
        if key in row:
            return int(row[key])
    raise ValueError("a metrics row needs an 'iteration' or 'epoch' field for its TensorBoard step")


def scalars(row: dict) -> dict[str, float]:
    """The row's numeric fields (booleans, None, lists and strings are not scalars)."""
    return {
        key: float(value)
        for key, value in row.items()
        if isinstance(value, numbers.Real) and not isinstance(value, bool)
    }


class MetricsLog:
    """Appends rows to ``run_dir/metrics.jsonl``; with ``tensorboard`` also writes them as scalars."""

    def __init__(self, run_dir: Path, tensorboard: bool = False):
        self.path = Path(run_dir) / "metrics.jsonl"
        self.writer = _writer(Path(run_dir) / "tensorboard") if tensorboard else None

    def append(self, row: dict) -> None:
        with self.path.open("a") as handle:
            handle.write(json.dumps(row) + "\n")
        if self.writer is not None:
            step = _step(row)
            for key, value in scalars(row).items():
                self.writer.add_scalar(key, value, step)
            self.writer.flush()  # so that a TensorBoard watching the run sees each row as it comes

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
