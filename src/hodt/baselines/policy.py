"""The two kinds of policy, told apart by type (DESIGN.md, information structure).

A ``LocalPolicy`` sees only the agents' aggregate information X_k (an ``Observation``). A
``GlobalPolicy`` is a genie: it is handed the scenario's global state explicitly (all gains,
all queues) and is a benchmark, not something an agent could run on its own.
"""

from __future__ import annotations

import torch

from hodt.envs.base import Observation


class LocalPolicy:
    """Acts on X_k only."""

    def act(self, observation: Observation) -> torch.Tensor:  # (E, K) action indices
        raise NotImplementedError


class GlobalPolicy:
    """Acts on the global state of the scenario (a genie benchmark)."""

    def act(self, state) -> torch.Tensor:  # (E, K) action indices
        raise NotImplementedError


def act(policy, env, observation: Observation) -> torch.Tensor:
    """Hand each policy exactly the information its type allows."""
    if isinstance(policy, LocalPolicy):
        return policy.act(observation)
    if isinstance(policy, GlobalPolicy):
        return policy.act(env.global_state())
    raise TypeError(f"{type(policy).__name__} is neither a LocalPolicy nor a GlobalPolicy")
