"""What the two batched simulators share: slots, traffic, queues, rewards and observations.

A scenario supplies the channel (its realization, spectral efficiency and observation features);
everything that is about traffic and the multi-agent structure lives here once.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from hodt.config import TrafficConfig
from hodt.envs.seeding import check_not_sealed
from hodt.envs.traffic import BitQueues, PacketDelays, poisson_arrivals


@dataclass
class Observation:
    """What each agent knows at the start of a slot: its aggregate information X_k.

    ``own`` is O_k; ``neighbors`` holds what each neighbor shares, by local neighbor index
    (strongest coupling first), zero-padded where ``neighbor_mask`` is False.
    """

    own: torch.Tensor  # (E, K, F)
    neighbors: torch.Tensor  # (E, K, N, F_shared)
    neighbor_mask: torch.Tensor  # (E, K, N) bool
    slot: int


@dataclass
class StepResult:
    observation: Observation | None  # next slot's observation; None once the episode is over
    reward: torch.Tensor  # (E, K) r_k = -sum_{i in D(k)} q_i (bits)
    spectral_efficiency: torch.Tensor  # (E, K) bit/s/Hz realized this slot
    served_bits: torch.Tensor  # (E, K)
    done: bool


def neighbor_table(adjacent: torch.Tensor, strength: torch.Tensor, max_neighbors: int):
    """Neighbor indices by local index from a boolean adjacency (E, K, K) and coupling strength.

    Returns ``index`` (E, K, N) with -1 padding and ``mask`` (E, K, N), neighbors sorted by
    decreasing strength, N = max_neighbors.
    """
    E, K, _ = adjacent.shape
    score = torch.where(adjacent, strength, torch.full_like(strength, -torch.inf))
    n = min(max_neighbors, K)
    top, index = torch.sort(score, dim=-1, descending=True)
    top, index = top[..., :n], index[..., :n]
    mask = torch.isfinite(top)
    index = torch.where(mask, index, -1)
    if n < max_neighbors:  # fewer links than neighbor slots: pad to the configured width
        pad = max_neighbors - n
        index = torch.cat([index, index.new_full((E, K, pad), -1)], dim=-1)
        mask = torch.cat([mask, mask.new_zeros((E, K, pad))], dim=-1)
    return index, mask


class BatchedEnv:
    """E episodes x K agents advancing in lock step. Subclasses define the channel."""

    def __init__(
        self,
        traffic: TrafficConfig,
        num_agents: int,
        purpose: str,
        seed: int,
        episodes: list[int],
        device: torch.device | str = "cpu",
    ):
        for key in episodes:  # sealed test episodes fail here, before any work
            check_not_sealed(*(tuple(key)[:2] if isinstance(key, (tuple, list)) else (purpose, seed)))
        self.traffic = traffic
        self.num_agents = num_agents
        self.purpose = purpose
        self.seed = seed
        self.episode_ids = list(episodes)
        self.num_episodes = len(self.episode_ids)
        self.device = torch.device(device)
        self.slot = 0
        self.queues: BitQueues | None = None
        self.neighbor_index: torch.Tensor | None = None  # (E, K, N) global index, -1 padded
        self.neighbor_mask: torch.Tensor | None = None

    # --- to be provided by a scenario -------------------------------------------------------
    def _reset_channel(self) -> None:
        raise NotImplementedError

    def _advance_channel(self) -> None:
        raise NotImplementedError

    def _transmit(self, actions: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """Spectral efficiency (E, K) of this slot for ``actions``; ``active`` = non-empty queue."""
        raise NotImplementedError

    def _observe(self) -> Observation:
        raise NotImplementedError

    # --- shared ------------------------------------------------------------------------------
    def reset(self) -> Observation:
        self.slot = 0
        self.queues = BitQueues(self.traffic, self.num_episodes, self.num_agents, self.device)
        self._arrivals = poisson_arrivals(
            self.traffic, self.num_agents, self.purpose, self.seed, self.episode_ids, self.device
        )
        self._reset_channel()
        self._prepare_sharing()
        self.queues.arrive(self._arrivals.next())
        return self._observe()

    @property
    def backlog(self) -> torch.Tensor:
        """Queued bits (E, K) after this slot's arrivals: q_{t-1} + zeta_t M."""
        return self.queues.backlog

    def _prepare_sharing(self) -> None:
        """Index tables for the per-slot neighbor exchange, built once per reset."""
        E, K, N = self.neighbor_index.shape
        safe = torch.where(self.neighbor_index < 0, K, self.neighbor_index)  # K = the zero row
        offsets = torch.arange(E, device=self.device)[:, None, None] * (K + 1)
        self._share_rows = (safe + offsets).reshape(-1)
        neighborhood = torch.eye(K, dtype=torch.float64, device=self.device).repeat(E, 1, 1)
        rows = torch.arange(K, device=self.device)[None, :, None].expand(E, K, N)
        neighborhood[torch.arange(E, device=self.device)[:, None, None].expand(E, K, N)[self.neighbor_mask],
                     rows[self.neighbor_mask], self.neighbor_index[self.neighbor_mask]] = 1.0
        self._neighborhood = neighborhood  # (E, K, K): 1 where i in D(k), row k

    def share(self, values: torch.Tensor) -> torch.Tensor:
        """What each neighbor sends: values (E, K, F) -> (E, K, N, F), zeros where padded."""
        E, K, F = values.shape
        padded = torch.cat([values, values.new_zeros(E, 1, F)], dim=1).reshape(E * (K + 1), F)
        return padded.index_select(0, self._share_rows).reshape(E, K, -1, F)

    def neighborhood_sum(self, values: torch.Tensor) -> torch.Tensor:
        """sum_{i in D(k)} values_i for every agent k: (E, K) -> (E, K)."""
        return torch.bmm(self._neighborhood, values.unsqueeze(-1)).squeeze(-1)

    def step(self, actions: torch.Tensor) -> StepResult:
        if self.slot >= self.traffic.slots:
            raise RuntimeError("episode is over; call reset()")
        actions = actions.to(self.device)
        active = self.backlog > 0  # a link with an empty queue transmits nothing
        se = self._transmit(actions, active)
        served = self.queues.serve(se)
        reward = -self.neighborhood_sum(self.queues.backlog)
        self.slot += 1
        done = self.slot >= self.traffic.slots
        observation = None
        if not done:
            self._advance_channel()
            self.queues.arrive(self._arrivals.next())
            observation = self._observe()
        return StepResult(observation, reward, se, served, done)

    def delays(self) -> PacketDelays:
        return self.queues.delays()
