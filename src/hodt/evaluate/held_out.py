"""Every method on several further held-out episodes, episode by episode.

The paper scores each method on one common evaluation episode, and so does the reproduction's main
table. One episode is one draw of layout, fading and traffic; a difference seen there may not hold
on another (docs/evaluation-episode.md). This module plays every method on the same E other
episodes (evaluation purpose, its own seed, indices 0..E-1, disjoint from every training,
exploration and validation episode by construction) and keeps, per method, the delay statistics
pooled over all their packets and each episode's mean delay, so that a change can be counted
episode by episode.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hodt.config import Config
from hodt.envs.traffic import PacketDelays
from hodt.evaluate.rollout import delay_stats, rollout
from hodt.models.dt_policy import DecisionTransformerPolicy, rollout_threads
from hodt.scenarios import SCENARIOS, Scenario
from hodt.train.pretrain import load_policy


def episode_scores(delays: PacketDelays, episodes: int) -> dict:
    """Pooled mean/p90/p99 (ms) and deliveries, plus ``episodes``: each episode's mean delay (ms;
    None where it delivered nothing)."""
    ms = delays.delay_s.double() * 1e3
    per_episode = [ms[delays.episode == e] for e in range(episodes)]
    return {**delay_stats(delays), "episodes": [float(m.mean()) if m.numel() else None for m in per_episode]}


def score_baseline(config: Config, scenario: Scenario, name: str, seed: int, episodes: int, device,
                   on_slot: Callable[[int], None] | None = None) -> dict:
    env = scenario.make_env(config, "evaluation", seed, range(episodes), device)
    result = rollout(env, scenario.make_policy(name, env, config, seed), on_slot=on_slot)
    return episode_scores(result.delays, episodes)


def play_run(model_path, config: Config, seed: int, episodes: int, device,
             on_slot: Callable[[int], None] | None = None) -> PacketDelays:
    """A trained DT (``model_path`` = its model.pt), greedy from its own target return, on evaluation
    episodes 0..episodes-1 of ``seed`` in the scenario it was trained for."""
    model, state = load_policy(model_path)
    env = SCENARIOS[state["scenario"]].make_env(config, "evaluation", seed, range(episodes), device)
    with rollout_threads(device):
        policy = DecisionTransformerPolicy(model.to(device), state["target_return"])
        return rollout(env, policy, on_slot=on_slot).delays


def score_run(model_path, config: Config, seed: int, episodes: int, device,
              on_slot: Callable[[int], None] | None = None) -> dict:
    return episode_scores(play_run(model_path, config, seed, episodes, device, on_slot), episodes)


def compare(row: dict, reference: dict) -> dict:
    """Median over episodes of row's change of mean delay against ``reference``'s (a fraction),
    and in how many episodes row is lower; episodes where either delivered nothing are left out."""
    ours = np.array([np.nan if v is None else v for v in row["episodes"]], dtype=float)
    theirs = np.array([np.nan if v is None else v for v in reference["episodes"]], dtype=float)
    change = ours / theirs - 1
    known = ~np.isnan(change)
    return {
        "median_change": float(np.median(change[known])) if known.any() else None,
        "episodes_better": int(np.sum(change[known] < 0)),
        "episodes_compared": int(known.sum()),
    }
