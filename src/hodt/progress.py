"""Progress bars: one live display, shared by every stage of a pipeline, or plain lines in a log.

Rich allows one live display at a time, so a stage either opens its own display (run alone) or
adds its bars to the display it is handed (run inside ``hodt reproduce``) and removes them when
it finishes, leaving the pipeline's own bar in place.

On a terminal the bars are live. Anywhere else (a log file, ``nohup``, CI) a live display draws
nothing, so an hour-long run would be silent: there the same object prints plain lines with the
figures a bar shows (description, n/total, status, elapsed). How often is a task's own choice,
the ``log`` field of ``add_task``:

  ``log="unit"``  a line each time the task completes a unit (an epoch, an iteration, a stage);
  ``log="end"``   a line when the task reaches its total (the default, so that slot-level bars
                  of collection and evaluation, updated every slot, give one line each);
  ``log="off"``   no line.

The field is an ordinary rich task field, so the live bars ignore it and callers pass it alike.
"""

from __future__ import annotations

import datetime
from contextlib import contextmanager
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)

LOG_MODES = ("unit", "end", "off")


def new_progress(console: Console | None = None) -> Progress:
    """Live bars on a terminal console, a :class:`LineProgress` anywhere else."""
    console = console or Console(stderr=True)
    columns = (
        TextColumn("{task.description:<18}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[status]}"),
        TimeElapsedColumn(),
    )
    if console.is_terminal:
        return Progress(*columns, console=console)
    return LineProgress(*columns, console=console)


class LineProgress(Progress):
    """A Progress without a live display that prints one plain line per logged event."""

    def __init__(self, *columns, console: Console | None = None, **options):
        super().__init__(*columns, console=console, disable=True, **options)

    def add_task(self, description: str, start: bool = True, total: float | None = 100.0,
                 completed: int = 0, visible: bool = True, **fields: Any) -> TaskID:
        fields.setdefault("log", "end")
        fields.setdefault("status", "")
        if fields["log"] not in LOG_MODES:
            raise ValueError(f"log must be one of {', '.join(LOG_MODES)}, got {fields['log']!r}")
        return super().add_task(description, start, total, completed, visible, **fields)

    def update(self, task_id: TaskID, **changes: Any) -> None:
        with self._lock:
            before = self._tasks[task_id].completed
            super().update(task_id, **changes)
            self._report(task_id, before)

    def advance(self, task_id: TaskID, advance: float = 1) -> None:
        with self._lock:
            before = self._tasks[task_id].completed
            super().advance(task_id, advance)
            self._report(task_id, before)

    def _report(self, task_id: TaskID, before: float) -> None:
        task = self._tasks[task_id]
        mode = task.fields.get("log", "end")
        if mode == "unit":
            due = int(task.completed) > int(before)
        elif mode == "end":
            due = task.total is not None and before < task.total <= task.completed
        else:
            due = False
        if due:
            self.console.out(self.line(task_id), highlight=False)

    def line(self, task_id: TaskID) -> str:
        """``description  n/total  status  h:mm:ss``, the figures of the task's bar."""
        task = self._tasks[task_id]
        total = "?" if task.total is None else f"{task.total:g}"
        elapsed = datetime.timedelta(seconds=int(task.elapsed or 0))
        parts = [task.description.strip(), f"{task.completed:g}/{total}", str(task.fields.get("status", "")),
                 str(elapsed)]
        return "  ".join(part for part in parts if part)


@contextmanager
def stage_progress(console: Console | None = None, shared: Progress | None = None):
    """Yields a Progress; bars a stage adds to a ``shared`` one are removed on exit."""
    if shared is None:
        with new_progress(console) as progress:
            yield progress
        return
    before = set(shared.task_ids)
    try:
        yield shared
    finally:
        for task in set(shared.task_ids) - before:
            shared.remove_task(task)
