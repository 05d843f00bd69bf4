"""Atomic, pickle-free checkpoints: tensors and plain Python only, read with weights_only=True."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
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


def read_identity(run_dir: Path) -> dict:
    """A run folder's config.json (its identity: the resolved config and its sources), or a one-line
    ``UserError`` naming the file when it is missing, not JSON, or not a hodt run's."""
    path = Path(run_dir) / "config.json"
    try:
        identity = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path} is missing; the run folder is incomplete: start the run again in another "
                        "--out") from None
    except (OSError, ValueError):
        raise UserError(f"{path} is not readable JSON; the run folder is damaged: start the run again in "
                        "another --out") from None
    if not isinstance(identity, dict) or not isinstance(identity.get("config"), dict):
        raise UserError(f"{path} is not a hodt run's config (no 'config' in it); the run folder is damaged: "
                        "start the run again in another --out")
    return identity


def differences(saved, current, prefix: str = "") -> list[str]:
    """``path: old -> new`` for every leaf where two nested dicts differ (missing leaves as None)."""
    if not (isinstance(saved, dict) and isinstance(current, dict)):
        return [] if saved == current else [f"{prefix or 'value'}: {saved!r} -> {current!r}"]
    lines = []
    for key in sorted(set(saved) | set(current), key=str):
        path = f"{prefix}.{key}" if prefix else str(key)
        lines += differences(saved.get(key), current.get(key), path)
    return lines


def refuse_changed_resume(run_dir: Path, saved: dict, current: dict, what: str = "config") -> None:
    """A ``--resume`` must continue the run it names: refuse one whose inputs differ, naming them."""
    changed = differences(saved, current)
    if changed:
        shown = "; ".join(changed[:4]) + (f"; and {len(changed) - 4} more" if len(changed) > 4 else "")
        raise UserError(f"--resume: {run_dir} was started with a different {what} ({shown}); "
                        "resume with the same settings or choose another --out")


def torch_threads() -> int:
    """The intra-op thread count training runs with; it is recorded in a run's config.json because
    another count changes the order of floating-point sums, so the weights drift apart."""
    return torch.get_num_threads()


@contextmanager
def training_threads(count: int) -> Iterator[None]:
    """A training run computes with exactly ``count`` intra-op threads (``pretrain.threads``,
    ``finetune.threads``), whatever the process's default; the previous count comes back after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def refuse_thread_change(run_dir: Path, saved: dict, allow: bool = False) -> None:
    """A resume continues with the thread count the run recorded, unless ``allow``
    (``--allow-thread-change``): another count gives other weights than an uninterrupted run."""
    recorded = saved.get("torch_threads")
    if allow or recorded is None or recorded == torch_threads():
        return
    raise UserError(f"--resume: {run_dir}: the run computed with {recorded} threads; resuming with "
                    f"{torch_threads()} gives other weights than an uninterrupted run: pass "
                    "--allow-thread-change to resume anyway")


def cpu_capability() -> str:
    """The vector instruction set torch's CPU kernels use here (e.g. AVX2, AVX512); it is recorded
    beside the thread count because other kernels sum in another order too (docs/reproducibility.md)."""
    return torch.backends.cpu.get_cpu_capability()


def warn_compute_change(run_dir: Path, saved: dict, console) -> None:
    """Warn when a resumed run computes differently from how it started: another thread count (let
    through by ``--allow-thread-change``) or other CPU kernels (either changes the order of
    floating-point sums)."""
    recorded = saved.get("torch_threads")
    if recorded is not None and recorded != torch_threads():
        console.print(f"warning: {run_dir} ran with {recorded} torch thread(s), this run has "
                      f"{torch_threads()}: the resumed weights will drift from an uninterrupted run "
                      f"(resume with {recorded} threads to continue exactly)", markup=False, soft_wrap=True)
    kernels = saved.get("cpu_capability")
    if kernels is not None and kernels != cpu_capability():
        console.print(f"warning: {run_dir} ran on {kernels} CPU kernels, this machine's are "
                      f"{cpu_capability()}: the resumed weights will drift from an uninterrupted run",
                      markup=False, soft_wrap=True)
