"""A new resource-management problem in about a hundred lines: dynamic channel selection.

K links on a line, 100 m apart, each choose one of C orthogonal sub-bands every slot (or stay
silent); a link is interfered only by the links on its own sub-band. Everything hodt needs is the
simulator's three hooks (the channel realization, what an action does, what an agent observes),
a config section, the baselines, and one ``Scenario`` entry; traffic, queues, delays, the reward
r_k = -sum_{i in D(k)} q_i, datasets, the decision transformer, pretraining, fine-tuning and
evaluation are hodt's, unchanged. docs/new-scenario.md walks through it; tests/test_new_scenario.py
runs it through collect -> pretrain -> finetune -> evaluate.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch

from hodt.baselines.policy import LocalPolicy, UniformRandom
from hodt.config import Config, TrafficConfig, param
from hodt.envs.base import BatchedEnv, Observation, neighbor_table
from hodt.envs.seeding import generators
from hodt.scenarios import SCENARIOS, Scenario


@dataclass(frozen=True)
class ChannelConfig:
    links: int = param(6, "links on a line", low=2)
    spacing_m: float = param(100.0, "distance between neighboring APs (m)", low=1.0)
    link_m: float = param(40.0, "AP-user distance (m)", low=1.0)
    channels: int = param(3, "orthogonal sub-bands; the action set adds silence", low=1)
    pathloss_exponent: float = param(3.0, "path-loss exponent", low=0.0)
    snr_db: float = param(20.0, "SNR of a link at distance link_m, alone on its band (dB)")
    traffic: TrafficConfig = field(default_factory=lambda: TrafficConfig(arrival_rate_pps=15.0))


OWN_FEATURES = ("direct_gain", "backlog_bits", "previous_se", "previous_channel")


class ChannelEnv(BatchedEnv):
    """Action 0 = silent, action c >= 1 = transmit on sub-band c at full power."""

    def __init__(self, config: ChannelConfig, purpose="evaluation", seed=0, episodes=(0,), device="cpu"):
        super().__init__(config.traffic, config.links, purpose, seed, list(episodes), device)
        self.config = config
        self.num_actions = config.channels + 1

    # 1. the channel realization: positions jitter per episode, from the layout stream
    def _reset_channel(self):
        c, E, K = self.config, self.num_episodes, self.num_agents
        jitter = torch.stack([torch.rand(K, generator=g, dtype=torch.float64) for g in
                              generators(self.purpose, self.seed, self.episode_ids, "layout")])
        ap = torch.arange(K, dtype=torch.float64) * c.spacing_m
        user = ap + c.link_m * (2 * jitter - 1).sign() * (0.5 + 0.5 * jitter)  # (E, K)
        distance = (ap[None, :, None] - user[:, None, :]).abs().clamp(min=1.0)  # [e, j, k]: AP j to user k
        self.gain = (distance / c.link_m) ** (-c.pathloss_exponent) * 10 ** (c.snr_db / 10)
        self.gain = self.gain.to(self.device)  # noise-normalized power gains
        adjacent = (torch.arange(K)[:, None] - torch.arange(K)[None, :]).abs() == 1
        strength = self.gain.transpose(1, 2)
        self.neighbor_index, self.neighbor_mask = neighbor_table(adjacent.expand(E, K, K).to(self.device),
                                                                 strength, max_neighbors=2)
        self.previous_se = torch.zeros(E, K, dtype=torch.float64, device=self.device)
        self.previous_channel = torch.zeros(E, K, dtype=torch.float64, device=self.device)

    def _advance_channel(self):
        pass  # a static channel; the queues still evolve

    # 2. what an action does: spectral efficiency of this slot
    def _transmit(self, actions, active):
        band = torch.where(active, actions, torch.zeros_like(actions))  # an empty queue stays silent
        on = band > 0
        same = (band[:, :, None] == band[:, None, :]) & on[:, :, None] & on[:, None, :]  # [e, j, k]
        received = (self.gain * same).sum(1)  # every transmitter on k's band, k itself included
        signal = torch.diagonal(self.gain, dim1=1, dim2=2) * on
        se = torch.log2(1 + signal / (1 + received - signal))
        self.previous_se, self.previous_channel = se, band.double()
        return se

    # 3. what an agent observes (its neighbors share the same quantities)
    def _observe(self):
        own = torch.stack([torch.diagonal(self.gain, dim1=1, dim2=2), self.backlog, self.previous_se,
                           self.previous_channel], dim=-1)
        return Observation(own, self.share(own), self.neighbor_mask, self.slot)


class RoundRobin(LocalPolicy):
    """A distributed heuristic: link k uses sub-band 1 + (k mod C), so neighbors never collide."""

    def __init__(self, env):
        self.env = env

    def act(self, observation):
        E, K = observation.own.shape[:2]
        band = 1 + torch.arange(K, device=observation.own.device) % self.env.config.channels
        return band.expand(E, K)


CHANNEL_METHODS = ("random", "round_robin")


def make_channel_policy(name, env, config, seed):
    return UniformRandom(env, seed) if name == "random" else RoundRobin(env)


@dataclass(frozen=True)
class ChannelStudyConfig(Config):
    """hodt's config tree plus the new section."""

    channel: ChannelConfig = field(default_factory=ChannelConfig)


def register() -> ChannelStudyConfig:
    """Add the scenario to hodt's registry; returns a config that carries its section."""
    SCENARIOS["channel"] = Scenario(
        name="channel",
        make_env=lambda config, purpose, seed, episodes, device: ChannelEnv(config.channel, purpose, seed,
                                                                            episodes, device),
        methods=CHANNEL_METHODS,
        information={"random": "local", "round_robin": "local"},  # neither reads another link's state
        make_policy=make_channel_policy,
        complementary_delay_plot=False,
        section="channel",
        own_features=lambda section: OWN_FEATURES,
        shared_features=lambda section: OWN_FEATURES,
        # what `hodt reproduce` collects its two datasets with
        datasets={"expert": "round_robin", "medium": "random"},
        labels={"round_robin": "round robin (Expert)", "random": "random (Medium)"},
    )
    return ChannelStudyConfig()


def with_overrides(config: ChannelStudyConfig, **sections) -> ChannelStudyConfig:
    return dataclasses.replace(config, **sections)
