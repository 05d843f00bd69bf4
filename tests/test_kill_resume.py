"""A run killed with SIGKILL at any point resumes with ``--resume`` to the very weights of a run
that was never interrupted (one thread, tiny config), at five points across pretrain and finetune."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

pytestmark = pytest.mark.slow

# Runs the CLI in a fresh process; with a kill point, the process SIGKILLs itself when it gets
# there, so nothing of Python's cleanup runs, as with `kill -9` from outside.
DRIVER = r"""
import os, signal, sys
from hodt import checkpoint
from hodt.cli import main
from hodt.train import finetune, pretrain

where, count = (sys.argv[1].split(":") + ["0"])[:2]
count, calls = int(count), []

def die_on(owner, name, after=False):
    real = getattr(owner, name)
    def wrapped(*args, **kwargs):
        calls.append(1)
        if len(calls) == count and not after:
            os.kill(os.getpid(), signal.SIGKILL)
        result = real(*args, **kwargs)
        if len(calls) == count and after:
            os.kill(os.getpid(), signal.SIGKILL)
        return result
    setattr(owner, name, wrapped)

if where == "step":
    die_on(pretrain.Pretrainer, "step")
elif where == "saved":
    die_on(checkpoint, "save", after=True)
elif where == "saving":
    die_on(checkpoint, "save")
elif where == "actor":
    die_on(finetune.FineTuner, "actor_step")
elif where == "finish":
    die_on(finetune.OnlineRun, "finish")
sys.exit(main(sys.argv[2:]))
"""

SETS = ["--set", "finetune.checkpoint_every=1", "--set", "finetune.iterations=4",
        "--set", "finetune.validation_episodes=1"]


def hodt(tmp_path, *args, kill: str = "none"):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", DRIVER, kill, *map(str, args)], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)


def weights(path):
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def same(a, b) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, tiny_config):
    root = tmp_path_factory.mktemp("uninterrupted")
    sets = tiny_config.sets() + SETS
    assert hodt(root, "collect", "power", "--policy", "itlinq", "--episodes", "2", "--out", "data.h5",
                *sets).returncode == 0
    assert hodt(root, "pretrain", "--dataset", "data.h5", "--out", "pre", *sets).returncode == 0
    assert hodt(root, "finetune", "--from", "pre", "--out", "fine", *sets).returncode == 0
    return root, sets


def killed_then_resumed(tmp_path, command: list, kill: str) -> None:
    killed = hodt(tmp_path, *command, kill=kill)
    assert killed.returncode == -9, killed.stderr
    assert not list(tmp_path.rglob("*.tmp*")) or kill == "saving"  # a kill mid-write may leave one
    resumed = hodt(tmp_path, *command, "--resume")
    assert resumed.returncode == 0, resumed.stderr


@pytest.mark.parametrize("kill", ["step:4", "saved:1"])
def test_pretraining_killed_resumes_exactly(uninterrupted, tmp_path, kill):
    root, sets = uninterrupted
    killed_then_resumed(tmp_path, ["pretrain", "--dataset", root / "data.h5", "--out", "pre", *sets], kill)
    assert same(weights(tmp_path / "pre" / "model.pt"), weights(root / "pre" / "model.pt"))


@pytest.mark.parametrize("kill", ["saving:5", "actor:5", "finish:1"])
def test_finetuning_killed_resumes_exactly(uninterrupted, tmp_path, kill):
    root, sets = uninterrupted
    command = ["finetune", "--from", root / "pre", "--dataset", root / "data.h5", "--out", "fine", *sets]
    killed_then_resumed(tmp_path, command, kill)
    assert same(weights(tmp_path / "fine" / "model.pt"), weights(root / "fine" / "model.pt"))
    assert (tmp_path / "fine" / "summary.json").is_file()
