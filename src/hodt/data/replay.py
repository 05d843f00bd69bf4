"""The fine-tuning replay buffer: anchors, online episodes, return-weighted block sampling.

A trajectory is one episode of all K agents. The buffer keeps a fixed **anchor** set (the
highest-return offline episodes) and a FIFO of the latest online episodes. A mini-batch draws
``anchor_fraction`` of its items from the anchors and the rest from the online episodes (all from
whichever pool is non-empty when the other is empty); within a pool an episode is picked with
probability softmax(z / temperature), z its return standardized over the whole buffer, or
uniformly without ``return_weighted``; then an agent and a context block uniformly.

Items are context blocks: slots cL .. cL + L - 1 of one agent. The policy's context restarts every
L slots (``models.decision_transformer.context_start``), so a block is exactly the history the
agent had when it acted, and the slot after a block starts a fresh context. An episode's return is
the mean over its agents of R_k(0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Episode:
    x: torch.Tensor  # (T, K, x_dim) normalized aggregate information
    returns: torch.Tensor  # (T, K) normalized return-to-go (hindsight, realized)
    actions: torch.Tensor  # (T, K) int64, actions played
    rewards: torch.Tensor  # (T, K) rewards scaled for the critic
    neighbor_index: torch.Tensor  # (K, N) int64, -1 padded
    neighbor_mask: torch.Tensor  # (K, N) bool
    episode_return: float  # mean over agents of the raw return R_k(0)
    neighbor_actions: torch.Tensor | None = None  # (T, K, N) each neighbor's action, 0 where padded
    explored: torch.Tensor | None = None  # (T, K) bool: an exploratory action (never in offline data)
    weights: torch.Tensor | None = None  # (T, K) float32: each agent-slot's cross-entropy weight

    def __post_init__(self):
        if self.explored is None:
            self.explored = torch.zeros(self.actions.shape, dtype=torch.bool)
        if self.neighbor_actions is None:
            safe = self.neighbor_index.clamp(min=0)
            self.neighbor_actions = self.actions[:, safe] * self.neighbor_mask


@dataclass
class Batch:
    returns: torch.Tensor  # (B, L)
    x: torch.Tensor  # (B, L, D)
    actions: torch.Tensor  # (B, L)
    slots: torch.Tensor  # (B, L)
    rewards: torch.Tensor  # (B, L)
    neighbor_actions: torch.Tensor  # (B, L, N)
    neighbor_mask: torch.Tensor  # (B, N)
    next_returns: torch.Tensor  # (B,) the slot after the block (a context start)
    next_x: torch.Tensor  # (B, D)
    next_neighbor_actions: torch.Tensor  # (B, N)
    has_next: torch.Tensor  # (B,) False when the block ends the episode
    anchor: torch.Tensor  # (B,) bool, drawn from the anchor pool
    explored: torch.Tensor  # (B, L) bool, exploratory actions
    weights: torch.Tensor | None = None  # (B, L) cross-entropy weights, when the episodes carry them


class ReplayBuffer:
    def __init__(
        self, context: int, capacity: int, anchor_fraction: float, return_weighted: bool, temperature: float
    ):
        self.context = context
        self.capacity = capacity
        self.anchor_fraction = anchor_fraction
        self.return_weighted = return_weighted
        self.temperature = temperature
        self.anchors: list[Episode] = []
        self.online: list[Episode] = []

    def add_anchor(self, episode: Episode) -> None:
        self.anchors.append(episode)

    def add(self, episode: Episode) -> None:
        self.online.append(episode)
        if len(self.online) > self.capacity:
            self.online.pop(0)

    def __len__(self) -> int:
        return len(self.anchors) + len(self.online)

    def probabilities(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-episode sampling probabilities within the anchor and the online pool."""
        returns = np.array([e.episode_return for e in self.anchors + self.online], dtype=np.float64)
        if self.return_weighted and returns.size > 1 and returns.std() > 0:
            z = (returns - returns.mean()) / returns.std()
            weights = np.exp((z - z.max()) / self.temperature)
        else:
            weights = np.ones_like(returns)
        split = len(self.anchors)
        pools = weights[:split], weights[split:]
        return tuple(w / w.sum() if w.size else w for w in pools)

    def _counts(self, batch: int) -> tuple[int, int]:
        if not self.online:
            return batch, 0
        if not self.anchors:
            return 0, batch
        anchored = int(round(batch * self.anchor_fraction))
        return anchored, batch - anchored

    def sample(self, batch: int, generator: torch.Generator) -> Batch:
        if len(self) == 0:
            raise ValueError("the replay buffer is empty")
        anchor_p, online_p = self.probabilities()
        n_anchor, n_online = self._counts(batch)
        items = []
        for pool, p, n, is_anchor in (
            (self.anchors, anchor_p, n_anchor, True),
            (self.online, online_p, n_online, False),
        ):
            if n == 0:
                continue
            picks = torch.multinomial(torch.from_numpy(p), n, replacement=True, generator=generator)
            for index in picks.tolist():
                items.append((pool[index], is_anchor))
        return self._gather(items, generator)

    def _gather(self, items, generator) -> Batch:
        fields: dict[str, list] = {name: [] for name in Batch.__dataclass_fields__}
        for episode, is_anchor in items:
            T, K = episode.actions.shape
            L = min(self.context, T)
            blocks = T // L  # the last T mod L slots never start a block
            agent = int(torch.randint(K, (1,), generator=generator))
            start = int(torch.randint(blocks, (1,), generator=generator)) * L
            rows = slice(start, start + L)
            neighbor_actions = episode.neighbor_actions[:, agent]  # (T, N)
            fields["returns"].append(episode.returns[rows, agent])
            fields["x"].append(episode.x[rows, agent])
            fields["actions"].append(episode.actions[rows, agent])
            fields["slots"].append(torch.arange(start, start + L))
            fields["rewards"].append(episode.rewards[rows, agent])
            fields["neighbor_actions"].append(neighbor_actions[rows])
            fields["neighbor_mask"].append(episode.neighbor_mask[agent])
            following = min(start + L, T - 1)
            fields["next_returns"].append(episode.returns[following, agent])
            fields["next_x"].append(episode.x[following, agent])
            fields["next_neighbor_actions"].append(neighbor_actions[following])
            fields["has_next"].append(torch.tensor(start + L < T))
            fields["anchor"].append(torch.tensor(is_anchor))
            fields["explored"].append(episode.explored[rows, agent])
            if episode.weights is not None:
                fields["weights"].append(episode.weights[rows, agent])
        if len(fields["weights"]) not in (0, len(items)):
            raise ValueError("some replayed episodes carry cross-entropy weights and others do not")
        return Batch(**{name: torch.stack(values) if values else None for name, values in fields.items()})
