"""A training run records how it computed (torch threads, CPU kernels), and a resume that computes
otherwise says that its weights will drift from an uninterrupted run."""

from __future__ import annotations

from rich.console import Console

from hodt import checkpoint


def _warnings(saved: dict) -> str:
    console = Console(record=True, width=300)
    checkpoint.warn_compute_change("RUN", saved, console)
    return console.export_text()


def test_the_same_threads_and_kernels_resume_silently():
    assert _warnings({"torch_threads": checkpoint.torch_threads(),
                      "cpu_capability": checkpoint.cpu_capability()}) == ""


def test_other_kernels_warn_and_name_both():
    text = _warnings({"torch_threads": checkpoint.torch_threads(), "cpu_capability": "NOT_THIS_ONE"})
    assert "ran on NOT_THIS_ONE CPU kernels" in text and checkpoint.cpu_capability() in text


def test_another_thread_count_warns():
    text = _warnings({"torch_threads": checkpoint.torch_threads() + 1})
    assert f"ran with {checkpoint.torch_threads() + 1} torch thread(s)" in text


def test_a_run_without_a_record_resumes_silently():
    assert _warnings({}) == ""
