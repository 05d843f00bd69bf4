"""Shared test setup: one thread, and the one tiny configuration every end-to-end test starts from."""

from __future__ import annotations

import pytest
import torch

from hodt.config import Config
from hodt.config import load as load_config

# The quick preset shrunk until a collect + pretrain + fine-tune chain takes seconds: one ring of
# cells, 24-slot episodes, a one-layer transformer of width 16, a few steps of everything.
TINY = {
    "power.rings": 1,
    "power.traffic.slots": 24,
    "beam.traffic.slots": 24,
    "pretrain.epochs": 2,
    "pretrain.steps_per_epoch": 3,
    "pretrain.batch_size": 8,
    "pretrain.warmup_steps": 2,
    "model.d_model": 16,
    "model.n_layer": 1,
    "model.n_head": 2,
    "model.context": 4,
    "finetune.iterations": 3,
    "finetune.actor_steps": 2,
    "finetune.batch_size": 4,
    "finetune.critic_warmup_iterations": 1,
    "finetune.lambda_rl_ramp_iterations": 2,
    "finetune.anchor_episodes": 1,
    "finetune.critic_hidden": 16,
}


class TinyConfig:
    """``tiny_config(**{"finetune.lambda_kl": 1.0})`` is the tiny config with that field changed;
    ``.but(...)`` makes a test file's own variant; ``.sets()`` gives the same as ``--set`` flags."""

    def __init__(self, overrides: dict):
        self.overrides = dict(overrides)

    def __call__(self, **extra) -> Config:
        return load_config("quick", {**self.overrides, **extra})

    def but(self, **extra) -> TinyConfig:
        return TinyConfig({**self.overrides, **extra})

    def sets(self, *sections: str, **extra) -> list[str]:
        """``--set`` flags of every field, or of the fields of ``sections`` only (e.g. "finetune")."""
        pairs = {**self.overrides, **extra}.items()
        return [arg for key, value in pairs if not sections or key.split(".")[0] in sections
                for arg in ("--set", f"{key}={value}")]


@pytest.fixture(scope="session")
def tiny_config() -> TinyConfig:
    return TinyConfig(TINY)


@pytest.fixture(autouse=True, scope="session")
def one_thread():
    """Tiny tensors on a shared 2-core machine: intra-op threads only add contention."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
