"""Neighborhood-correlated, temporally extended exploration (paper Sec. II-D, epsilon_z-greedy).

Each slot every agent becomes an exploration centre with probability epsilon and sends a one-bit
trigger to its neighbors. Every triggered agent that is not already committed samples an action
uniformly and holds it for ``hold_slots`` slots (the trigger slot included); committed agents keep
their action until their commitment runs out; everyone else follows the policy. With
``correlated=False`` only the centre itself is triggered (independent epsilon_z-greedy), and
``hold_slots=1`` removes the temporal extension: the two ablations of the mechanism.

Only local information is used: the trigger travels over the same neighbor links as the shared
observations, and every agent draws its own exploratory action. ``ExploringPolicy`` puts the
process on top of the actor during a rollout.
"""

from __future__ import annotations

import torch

from hodt.baselines.policy import LocalPolicy
from hodt.models.dt_policy import DecisionTransformerPolicy


class NeighborhoodExploration:
    """Stateful exploration over E episodes x K agents; call once per slot."""

    def __init__(
        self,
        neighbor_index: torch.Tensor,
        neighbor_mask: torch.Tensor,
        num_actions: int,
        epsilon: float,
        hold_slots: int,
        correlated: bool = True,
        generator: torch.Generator | None = None,
    ):
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        if hold_slots < 1:
            raise ValueError(f"hold_slots must be >= 1, got {hold_slots}")
        E, K, _ = neighbor_index.shape
        self.num_actions = num_actions
        self.epsilon = epsilon
        self.hold_slots = hold_slots
        self.generator = generator
        # reach[e, c, k] = 1 when a trigger by centre c reaches agent k (c itself, and its neighbors)
        reach = torch.eye(K, dtype=torch.bool).repeat(E, 1, 1)
        if correlated:
            episodes = torch.arange(E)[:, None, None].expand_as(neighbor_index)
            centres = torch.arange(K)[None, :, None].expand_as(neighbor_index)
            mask = neighbor_mask.cpu()
            reach[episodes[mask], centres[mask], neighbor_index.cpu()[mask]] = True
        self.reach = reach.float()
        self.remaining = torch.zeros(E, K, dtype=torch.long)  # slots still committed
        self.held = torch.zeros(E, K, dtype=torch.long)  # the committed exploratory action

    def __call__(self, policy_actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Actions to play (E, K) and which agents played an exploratory action (E, K)."""
        device = policy_actions.device
        E, K = self.remaining.shape
        centres = torch.rand(E, K, generator=self.generator) < self.epsilon
        triggered = torch.bmm(centres.float().unsqueeze(1), self.reach).squeeze(1) > 0
        fresh = triggered & (self.remaining == 0)  # committed agents keep their action
        draws = torch.randint(self.num_actions, (E, K), generator=self.generator)
        self.held = torch.where(fresh, draws, self.held)
        self.remaining = torch.where(fresh, self.hold_slots, self.remaining)
        exploring = self.remaining > 0
        actions = torch.where(exploring.to(device), self.held.to(device), policy_actions)
        self.remaining = (self.remaining - 1).clamp(min=0)
        return actions, exploring.to(device)


class ExploringPolicy(LocalPolicy):
    """The actor on every row; the first ``explore_rows`` rows get the exploration process on top.
    The transformer's history records the played action; ``exploring`` logs, slot by slot, which
    agents played an exploratory action."""

    def __init__(self, actor: DecisionTransformerPolicy, explore_rows: int, make_exploration):
        self.actor = actor
        self.explore_rows = explore_rows
        self.make_exploration = make_exploration  # called at the start of the episode
        self.exploration: NeighborhoodExploration | None = None
        self.explored = 0
        self.exploring: list[torch.Tensor] = []  # per slot (E, K) bool, on the CPU

    def act(self, observation):
        actions = self.actor.act(observation)
        if observation.slot == 0:
            self.exploration = self.make_exploration()
            self.exploring = []
        exploring = torch.zeros(actions.shape, dtype=torch.bool, device=actions.device)
        if self.exploration is not None and self.explore_rows:
            rows = slice(0, self.explore_rows)
            explored, exploring[rows] = self.exploration(actions[rows])
            actions = torch.cat([explored, actions[self.explore_rows :]])
            self.explored += int(exploring.sum())
            self.actor.played(actions)
        self.exploring.append(exploring.cpu())
        return actions

    def record(self, reward):
        self.actor.record(reward)
