"""Replay episodes of fine-tuning: made from a recorded rollout or an offline dataset's episode, with
the rewards the critics regress on, and what a buffer of them takes in memory."""

from __future__ import annotations

from collections.abc import Callable

import torch

from hodt import files
from hodt.config import FinetuneConfig
from hodt.data.replay import Episode
from hodt.models.decision_transformer import DecisionTransformer, DTConfig
from hodt.rollout import EpisodeResult


def returns_to_go(rewards: torch.Tensor) -> torch.Tensor:
    """rewards (T, ...) -> the sum of each slot's reward and every later one's."""
    return rewards.flip(0).cumsum(0).flip(0)


def make_episode(
    model: DecisionTransformer,
    own,
    neighbors,
    neighbor_mask,
    neighbor_index,
    actions,
    rewards,
    critic_view: Callable[[torch.Tensor], torch.Tensor],
    explored=None,
    weight_feature: int | None = None,
) -> Episode:
    """own (T, K, F), neighbors (T, K, N, F_s), neighbor_mask/index (K, N), actions/rewards (T, K);
    ``critic_view`` maps the float64 rewards to what the critics regress on (``critic_rewards``);
    ``explored`` (T, K) marks exploratory actions (in offline data, a perturbed teacher's random ones);
    ``weight_feature``: the entry of O_k whose value weighs each agent-slot in the cross-entropy
    (None: every one alike)."""
    own, neighbors = torch.as_tensor(own), torch.as_tensor(neighbors)
    mask = torch.as_tensor(neighbor_mask).bool()
    rewards = torch.as_tensor(rewards, dtype=torch.float64)
    T, K = rewards.shape
    rtg = returns_to_go(rewards)
    with torch.no_grad():
        x = model.scaler(own, neighbors, mask[None].expand(T, K, -1)).cpu()
        returns = model.scaler.returns(rtg.to(model.scaler.return_scale.device)).cpu()
    return Episode(
        x=x,
        returns=returns,
        actions=torch.as_tensor(actions).long(),
        rewards=critic_view(rewards),
        neighbor_index=torch.as_tensor(neighbor_index).long(),
        neighbor_mask=mask,
        episode_return=float(rtg[0].mean()),
        explored=torch.zeros(T, K, dtype=torch.bool)
        if explored is None
        else torch.as_tensor(explored).bool(),
        weights=None if weight_feature is None else own[..., weight_feature].float().contiguous(),
    )


def scoped_rewards(rewards: torch.Tensor, scope: str) -> torch.Tensor:
    """The per-slot reward (T, K) the critics learn for each agent: its own r_k (own, the paper's) or
    the mean over all agents of r_m (team: sum_m r_m / K, the same for every agent)."""
    if scope == "own":
        return rewards
    return rewards.mean(dim=1, keepdim=True).expand_as(rewards)


def critic_rewards(rewards: torch.Tensor, *, scale: float, transform: str, scope: str) -> torch.Tensor:
    """What the critics regress on: the ``scope``d reward r over s, or sign(r) log1p(|r| / s) to
    tame the heavy tail of episodes whose queues explode (s: the dataset's mean per-slot |r|)."""
    scaled = scoped_rewards(rewards, scope) / scale
    if transform == "log":
        scaled = torch.sign(scaled) * torch.log1p(scaled.abs())
    return scaled.float()


def episode_arrays(played: EpisodeResult, exploring: list[torch.Tensor] | None, row: int) -> dict:
    """Row ``row`` of a recorded rollout as the arrays of one replay episode (on the CPU)."""
    T, _, K = played.actions.shape
    explored = torch.zeros(T, K, dtype=torch.bool) if exploring is None else torch.stack(exploring)[:, row]
    return {
        "own": played.own[:, row].contiguous(),
        "neighbors": played.neighbors[:, row].contiguous(),
        "neighbor_mask": played.neighbor_mask[row].contiguous(),
        "neighbor_index": played.neighbor_index[row].contiguous(),
        "actions": played.actions[:, row].cpu().contiguous(),
        "rewards": played.rewards[:, row].contiguous(),
        "explored": explored.contiguous(),
    }


def check_replay_memory(f: FinetuneConfig, shape: DTConfig, anchored: bool, slots: int, agents: int) -> None:
    """A full replay buffer (online episodes and, when ``anchored``, anchors) must fit in the
    available memory."""
    # per slot and agent: X_k and the return (float32), action and neighbors' actions (int64),
    # critic reward (float32), exploration flag, and the cross-entropy weight when there is one
    weighted = f.loss_weighting != "uniform"
    per_episode = slots * agents * (4 * (shape.x_dim + 2 + weighted) + 8 * (shape.max_neighbors + 1) + 1)
    episodes = f.replay_episodes + (f.anchor_episodes if anchored else 0)
    files.check_memory(
        episodes * per_episode,
        f"a replay buffer of {episodes} episodes",
        "lower finetune.replay_episodes (or finetune.anchor_episodes)",
    )
