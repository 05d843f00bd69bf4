"""The two kinds of policy, told apart by type (docs/model.md, information structure).

A ``LocalPolicy`` sees only the agents' aggregate information X_k (an ``Observation``). A
``GlobalPolicy`` is a genie: it is handed the scenario's global state explicitly (all gains,
all queues) and is a benchmark, not something an agent could run on its own.
"""

from __future__ import annotations

import torch

from hodt.envs.base import Observation
from hodt.envs.seeding import ChunkedDraws, generators

ACTION_CHUNK = 100  # slots of random actions drawn per generator call


class LocalPolicy:
    """Acts on X_k only."""

    def act(self, observation: Observation) -> torch.Tensor:  # (E, K) action indices
        raise NotImplementedError


class GlobalPolicy:
    """Acts on the global state of the scenario (a genie benchmark)."""

    def act(self, state) -> torch.Tensor:  # (E, K) action indices
        raise NotImplementedError


class UniformRandom(LocalPolicy):
    """Every agent picks any action (0 included) uniformly at random each slot: random power,
    random beam. Seeded per episode from the ``policy`` purpose, independent of the channel."""

    information = "local"

    def __init__(self, env, seed: int = 0):
        shape = (ACTION_CHUNK, env.num_agents)

        def draw(generator, _chunk):
            return torch.randint(env.num_actions, shape, generator=generator)

        gens = generators("policy", seed, env.episode_ids, "actions")
        self.draws = ChunkedDraws(gens, draw, ACTION_CHUNK, env.device, limit=env.traffic.slots)

    def act(self, observation):
        return self.draws.next()


class NoisyTeacher:
    """A teacher whose played actions are perturbed while its own choices are kept as labels.

    On each agent-slot with packets queued, with probability ``epsilon`` the action played is
    drawn uniformly from all actions (the teacher's included); ``labels`` collects what the teacher
    chose on every slot. Recording a dataset this way puts states off the teacher's own path, with
    the teacher's decision on each, into the data (docs/experiments/perturbed-teacher/README.md).
    Draws come from the episode's ``action-noise`` stream, so they do not depend on the batch.
    """

    def __init__(self, teacher, env, epsilon: float, seed: int = 0):
        self.teacher, self.epsilon, self.num_actions = teacher, epsilon, env.num_actions
        self.labels: list[torch.Tensor] = []
        shape = (ACTION_CHUNK, env.num_agents)

        def draw(generator, _chunk):
            return torch.rand(shape, generator=generator, dtype=torch.float64)

        gens = generators("dataset", seed, env.episode_ids, "action-noise")
        self.draws = ChunkedDraws(gens, draw, ACTION_CHUNK, env.device, limit=env.traffic.slots)

    def choose(self, env, observation: Observation) -> torch.Tensor:
        label = act(self.teacher, env, observation)
        self.labels.append(label)
        uniform = self.draws.next()  # one draw decides both whether and what: u < eps, floor(u A / eps)
        replaced = (uniform < self.epsilon) & (env.backlog > 0)
        random_action = (uniform / self.epsilon * self.num_actions).long().clamp(max=self.num_actions - 1)
        return torch.where(replaced, random_action, label)


def act(policy, env, observation: Observation) -> torch.Tensor:
    """Hand each policy exactly the information its type allows."""
    if isinstance(policy, NoisyTeacher):
        return policy.choose(env, observation)
    if isinstance(policy, LocalPolicy):
        return policy.act(observation)
    if isinstance(policy, GlobalPolicy):
        return policy.act(env.global_state())
    raise TypeError(f"{type(policy).__name__} is neither a LocalPolicy nor a GlobalPolicy")
