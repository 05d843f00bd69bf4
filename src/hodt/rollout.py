"""The one episode loop: any policy through any batched simulator.

Evaluation, dataset collection and fine-tuning all play their episodes through ``rollout``; what
they keep differs only in what they ask it to record.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from hodt.baselines.policy import act
from hodt.envs.traffic import PacketDelays


@dataclass
class EpisodeResult:
    delays: PacketDelays
    returns: torch.Tensor  # (E, K) sum of r_k over the episode, accumulated slot by slot (float64)
    actions: torch.Tensor  # (T, E, K)
    rewards: torch.Tensor | None = None  # (T, E, K) on the CPU, with ``keep_rewards``
    own: torch.Tensor | None = None  # (T, R, K, F) of the first R = ``record_rows`` episodes
    neighbors: torch.Tensor | None = None  # (T, R, K, N, F_s)
    neighbor_mask: torch.Tensor | None = None  # (E, K, N)
    neighbor_index: torch.Tensor | None = None  # (E, K, N)
    queued_slots: torch.Tensor | None = None  # (E,) agent-slots that began with packets queued
    transmitting_slots: torch.Tensor | None = None  # (E,) of those, the agent-slots not silent (action > 0)

    @property
    def transmit_fraction(self) -> float:
        """Share of the agent-slots with packets queued on which the policy transmitted (action 0
        is silence in every scenario; an empty queue is silent whatever the action)."""
        queued = float(self.queued_slots.sum())
        return float(self.transmitting_slots.sum()) / queued if queued else float("nan")


def rollout(env, policy, on_slot: Callable[[int], None] | None = None, *, record_rows: int = 0,
            keep_rewards: bool = False) -> EpisodeResult:
    """Run ``policy`` for one full episode of every environment in the batch.

    ``record_rows``: also keep what the agents of the first rows observed (float32, CPU), as a
    dataset or a replay buffer needs it. ``keep_rewards``: keep every slot's rewards.
    """
    observation = env.reset()
    returns = torch.zeros(env.num_episodes, env.num_agents, dtype=torch.float64, device=env.device)
    actions, rewards, own, neighbors = [], [], [], []
    queued = torch.zeros(env.num_episodes, dtype=torch.long, device=env.device)
    transmitting = torch.zeros_like(queued)
    done = False
    while not done:
        action = act(policy, env, observation)
        if record_rows:
            own.append(observation.own[:record_rows].float().cpu())
            neighbors.append(observation.neighbors[:record_rows].float().cpu())
        has_packets = env.backlog > 0
        queued += has_packets.sum(dim=1)
        transmitting += (has_packets & (action > 0)).sum(dim=1)
        step = env.step(action)
        returns += step.reward
        if hasattr(policy, "record"):  # return-conditioned policies track their target
            policy.record(step.reward)
        actions.append(action)
        if keep_rewards:
            rewards.append(step.reward.cpu())
        observation, done = step.observation, step.done
        if on_slot is not None:
            on_slot(env.slot)
    result = EpisodeResult(env.delays(), returns, torch.stack(actions), queued_slots=queued.cpu(),
                           transmitting_slots=transmitting.cpu())
    if keep_rewards:
        result.rewards = torch.stack(rewards)
    if record_rows:
        result.own, result.neighbors = torch.stack(own), torch.stack(neighbors)
        result.neighbor_mask, result.neighbor_index = env.neighbor_mask.cpu(), env.neighbor_index.cpu()
    return result
