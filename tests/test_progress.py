"""Progress away from a terminal: one plain line per epoch or iteration, few for slot-level bars."""

from __future__ import annotations

import io

import pytest
from rich.console import Console

from hodt.progress import LineProgress, new_progress, stage_progress


def log_console() -> tuple[Console, io.StringIO]:
    buffer = io.StringIO()
    return Console(file=buffer, width=80), buffer  # a StringIO is not a terminal


def test_a_terminal_gets_the_live_bars_and_a_log_gets_lines():
    assert not isinstance(new_progress(Console(file=io.StringIO(), force_terminal=True)), LineProgress)
    console, _ = log_console()
    assert not console.is_terminal
    assert isinstance(new_progress(console), LineProgress)


def test_one_line_per_unit_with_the_figures_of_the_bar():
    console, buffer = log_console()
    with new_progress(console) as progress:
        task = progress.add_task("epochs", total=3, status="", log="unit")
        for epoch in range(3):
            progress.update(task, advance=1, status=f"delay {10.0 + epoch:.1f} ms")
    lines = buffer.getvalue().splitlines()
    assert len(lines) == 3
    assert lines[0].startswith("epochs  1/3  delay 10.0 ms  0:00:0")
    assert lines[2].startswith("epochs  3/3  delay 12.0 ms")


def test_a_resumed_task_logs_only_the_units_it_runs():
    console, buffer = log_console()
    with new_progress(console) as progress:
        task = progress.add_task("fine-tune", total=5, completed=3, status="", log="unit")
        progress.advance(task)
        progress.advance(task)
    assert [line.split("  ")[1] for line in buffer.getvalue().splitlines()] == ["4/5", "5/5"]


def test_a_slot_level_task_logs_once_at_completion_however_often_it_is_updated():
    console, buffer = log_console()
    with new_progress(console) as progress:
        task = progress.add_task("full_power", total=500, status="")
        for slot in range(1, 501):
            progress.update(task, completed=slot)
        progress.update(task, completed=500)  # a repeated final update is no new completion
        progress.remove_task(task)
    lines = buffer.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("full_power  500/500")


def test_a_reset_inner_bar_logs_once_per_round_and_off_never():
    console, buffer = log_console()
    with new_progress(console) as progress:
        steps = progress.add_task("steps ", total=4, status="")
        quiet = progress.add_task("quiet", total=4, status="", log="off")
        for _ in range(2):
            progress.reset(steps)
            for _ in range(4):
                progress.update(steps, advance=1, status="loss 0.5")
                progress.advance(quiet)
    assert buffer.getvalue().splitlines() == ["steps  4/4  loss 0.5  0:00:00"] * 2


def test_a_stage_adds_its_lines_to_a_shared_progress_and_removes_its_bars():
    console, buffer = log_console()
    with new_progress(console) as shared:
        overall = shared.add_task("reproduce", total=2, status="power", log="unit")
        with stage_progress(console, shared) as progress:
            inner = progress.add_task("epochs", total=1, status="", log="unit")
            progress.advance(inner)
        assert shared.task_ids == [overall]
        shared.update(overall, advance=1, status="pretrain")
    assert [line.split("  ")[0] for line in buffer.getvalue().splitlines()] == ["epochs", "reproduce"]


def test_an_unknown_log_mode_is_refused():
    console, _ = log_console()
    with pytest.raises(ValueError, match="log must be one of"):
        new_progress(console).add_task("x", total=1, log="sometimes")
