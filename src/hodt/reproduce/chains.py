"""The expert and the medium chains of a reproduction in parallel processes.

Each chain (collect, pretrain, fine-tune) is independent of the other, so ``hodt reproduce`` runs
the unfinished ones side by side: one process per chain (one intra-op thread by default, so the two
share a 2-core machine), each writing its stage folders as ``--only`` does and its progress to
``OUT/chains/<chain>.log``. Its training stages compute with their config's thread count
(``pretrain.threads``, ``finetune.threads``), as in one process, so they are the same stages. The
parent reports their last lines while it waits, then finds their stages finished and goes on.
The chains end with the parent: an interrupted or signalled parent terminates them, and on Linux
the kernel sends them SIGTERM if the parent dies without a word (``kill -9``). A chain ends on
SIGTERM, SIGHUP or SIGINT as on Ctrl-C, its finished checkpoints kept for the next run.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console

from hodt import config as configuration
from hodt.config import Config
from hodt.errors import UserError
from hodt.files import write_json


def last_line(log: Path) -> str:
    lines = log.read_text(errors="replace").strip().splitlines() if log.is_file() else []
    return lines[-1].strip() if lines else "starting"


def _die_with_parent():
    """``preexec_fn`` of a chain: SIGTERM when the parent ends (Linux); None elsewhere."""
    if not sys.platform.startswith("linux"):
        return None
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    parent = os.getpid()

    def arrange():
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent ended before the request took hold
            os._exit(143)

    return arrange


def run_in_parallel(scenario_name: str, config: Config, seed: int, out: Path, device, qualities: list[str],
                    console: Console, tensorboard: bool = False, poll_seconds: float = 30.0,
                    allow_thread_change: bool = False) -> None:
    """Run the chains ``qualities`` in one process each and wait for all of them."""
    folder = Path(out) / "chains"
    write_json(configuration.to_dict(config), folder / "config.json")
    running = {}
    arrange = _die_with_parent()
    for quality in qualities:
        log = folder / f"{quality}.log"
        command = [sys.executable, "-m", "hodt.reproduce.chains", str(folder / "config.json"), scenario_name,
                   str(seed), str(out), quality, str(device), *(["--tensorboard"] if tensorboard else []),
                   *(["--allow-thread-change"] if allow_thread_change else [])]
        with log.open("w") as handle:
            running[quality] = (subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT,
                                                 env={**os.environ, "OMP_NUM_THREADS": "1"},
                                                 preexec_fn=arrange), log)
    console.print(f"chains {', '.join(qualities)} run in parallel; logs in {folder}",
                  markup=False, soft_wrap=True)
    _wait(running, console, poll_seconds)


def _wait(running: dict, console: Console, poll_seconds: float) -> None:
    last_report = time.monotonic()
    try:
        while any(process.poll() is None for process, _ in running.values()):
            time.sleep(min(1.0, poll_seconds))
            if time.monotonic() - last_report >= poll_seconds:
                last_report = time.monotonic()
                status = "; ".join(f"{q}: {last_line(log)}" for q, (_, log) in running.items())
                console.print(f"chains: {status}", markup=False, soft_wrap=True)
    finally:
        _stop([process for process, _ in running.values()])
    for quality, (process, log) in running.items():
        if process.returncode != 0:
            raise UserError(f"the {quality} chain failed (exit {process.returncode}): {last_line(log)}; "
                            f"its log is {log}")


def _stop(processes: list[subprocess.Popen], grace_seconds: float = 30.0) -> None:
    """Terminate the chains still running (an interrupted parent takes its chains with it); kill
    one that has not ended within ``grace_seconds``."""
    alive = [process for process in processes if process.poll() is None]
    for process in alive:
        process.terminate()
    deadline = time.monotonic() + grace_seconds
    for process in alive:
        try:
            process.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def _end_on_signals() -> None:
    def interrupt(number, frame):
        raise KeyboardInterrupt

    for number in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        if not (number == signal.SIGHUP and signal.getsignal(number) == signal.SIG_IGN):  # nohup
            signal.signal(number, interrupt)


def main(argv: list[str]) -> int:
    """``python -m hodt.reproduce.chains CONFIG.json SCENARIO SEED OUT QUALITY DEVICE [--tensorboard]
    [--allow-thread-change]``"""
    import torch

    from hodt.reproduce.pipeline import reproduce

    _end_on_signals()
    config_path, scenario_name, seed, out, quality, device = argv[:6]
    config = configuration.from_dict(Config, json.loads(Path(config_path).read_text()))
    try:
        reproduce(scenario_name, config, int(seed), Path(out), torch.device(device), only=quality,
                  tensorboard="--tensorboard" in argv[6:],
                  allow_thread_change="--allow-thread-change" in argv[6:])
    except KeyboardInterrupt:
        print(f"the {quality} chain stopped; its finished stages and checkpoints are kept", flush=True)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
