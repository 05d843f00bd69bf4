"""What a training run leaves for a person watching it: a line per epoch in a log file, and
TensorBoard event files when asked."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from hodt.cli import main


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, tiny_config):
    path = tmp_path_factory.mktemp("data") / "d.h5"
    assert main(["collect", "power", "--policy", "itlinq", "--episodes", "2", "--out", str(path),
                 *tiny_config.sets()]) == 0
    return path


def test_pretraining_writes_tensorboard_events_beside_the_metrics(dataset, tmp_path, tiny_config):
    pytest.importorskip("tensorboard")
    run = tmp_path / "run"
    assert main(["pretrain", "--dataset", str(dataset), "--out", str(run), "--tensorboard",
                 *tiny_config.sets()]) == 0
    assert (run / "metrics.jsonl").read_text().count("\n") == 2  # two epochs
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))


@pytest.mark.slow
def test_a_log_file_gets_a_line_per_epoch(dataset, tmp_path, tiny_config):
    log = tmp_path / "log"
    command = [sys.executable, "-m", "hodt.cli", "pretrain", "--dataset", str(dataset),
               "--out", str(tmp_path / "run"), *tiny_config.sets()]
    with log.open("w") as handle:  # `hodt pretrain ... > log 2>&1`: not a terminal
        done = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT,
                              env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    assert done.returncode == 0
    epochs = [line for line in log.read_text().splitlines() if line.startswith("epochs")]
    assert [line.split()[1] for line in epochs] == ["1/2", "2/2"]


def test_a_replay_buffer_larger_than_the_memory_is_refused(tmp_path, capsys, tiny_config):
    args = ["finetune", "--scratch", "power", "--out", str(tmp_path / "run"), *tiny_config.sets(),
            "--set", "finetune.replay_episodes=1000000000000"]
    assert main(args) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert error.startswith("hodt: error: a replay buffer of") and "finetune.replay_episodes" in error
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_the_replay_buffer_is_checked_once_a_process(tmp_path, capsys, tiny_config, monkeypatch):
    """Once, at the first episode: a check at every iteration would stop a long run when another
    process holds memory for a moment, although the buffer it checks was sized at the start."""
    import hodt.train.finetune as finetune_module

    checks = []
    real = finetune_module.check_replay_memory
    monkeypatch.setattr(finetune_module, "check_replay_memory", lambda *a: checks.append(real(*a)))
    args = ["finetune", "--scratch", "power", "--out", str(tmp_path / "run"), *tiny_config.sets()]
    assert main(args) == 0
    capsys.readouterr()
    assert len(checks) == 1
