"""Progress bars: one live display, shared by every stage of a pipeline.

Rich allows one live display at a time, so a stage either opens its own display (run alone) or
adds its bars to the display it is handed (run inside ``hodt reproduce``) and removes them when
it finishes, leaving the pipeline's own bar in place.
"""

from __future__ import annotations

from contextlib import contextmanager

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn


def new_progress(console: Console | None = None) -> Progress:
    return Progress(
        TextColumn("{task.description:<18}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[status]}"),
        TimeElapsedColumn(),
        console=console or Console(stderr=True),
    )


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
