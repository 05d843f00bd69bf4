"""Twin critics for online fine-tuning (paper Sec. II-C, II-D).

Each critic is a memoryless two-layer MLP shared by all agents, mapping an agent's aggregate
information X_k (the same normalized vector the transformer embeds) to one value per discrete
action. With ``neighbor_actions`` the critic also reads the neighbors' concurrent actions, one-hot
by local neighbor index and zeroed for padded neighbors: Q(X_k, a_k; {a_j}, j in D(k) minus k).
The critics exist only at training time; execution uses the actor alone, on local information.
"""

from __future__ import annotations

import copy

import torch
import torch.nn as nn
import torch.nn.functional as F


class Critic(nn.Module):
    def __init__(
        self, x_dim: int, max_neighbors: int, num_actions: int, hidden: int, neighbor_actions: bool = True
    ):
        super().__init__()
        self.num_actions = num_actions
        self.neighbor_actions = neighbor_actions
        inputs = x_dim + (max_neighbors * num_actions if neighbor_actions else 0)
        self.net = nn.Sequential(
            nn.Linear(inputs, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, num_actions),
        )

    def forward(self, x: torch.Tensor, neighbor_actions: torch.Tensor, neighbor_mask: torch.Tensor):
        """x (..., x_dim), neighbor_actions (..., N) (any value where masked), mask (..., N) -> (..., A)."""
        if self.neighbor_actions:
            one_hot = F.one_hot(neighbor_actions.clamp(min=0), self.num_actions).float()
            one_hot = one_hot * neighbor_mask[..., None].float()
            x = torch.cat([x, one_hot.flatten(-2)], dim=-1)
        return self.net(x)


class TwinCritics(nn.Module):
    """Q_phi1, Q_phi2 and their Polyak-averaged targets. With ``twin=False`` only Q_phi1 exists and
    the bootstrap uses its target alone (the TD3 ablation)."""

    def __init__(
        self,
        x_dim: int,
        max_neighbors: int,
        num_actions: int,
        hidden: int,
        neighbor_actions: bool = True,
        twin: bool = True,
    ):
        super().__init__()
        count = 2 if twin else 1
        self.online = nn.ModuleList(
            Critic(x_dim, max_neighbors, num_actions, hidden, neighbor_actions) for _ in range(count)
        )
        self.target = copy.deepcopy(self.online).requires_grad_(False)

    def values(self, x, neighbor_actions, neighbor_mask) -> list[torch.Tensor]:
        return [critic(x, neighbor_actions, neighbor_mask) for critic in self.online]

    @torch.no_grad()
    def target_minimum(self, x, neighbor_actions, neighbor_mask) -> torch.Tensor:
        values = [critic(x, neighbor_actions, neighbor_mask) for critic in self.target]
        return torch.stack(values).amin(dim=0)


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, kappa: float) -> None:
    """target <- kappa * online + (1 - kappa) * target, parameter by parameter; buffers copied."""
    for t, o in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(o, kappa)
    for t, o in zip(target.buffers(), online.buffers(), strict=True):
        t.copy_(o)
