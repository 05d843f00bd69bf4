"""Scoring a policy on a set of episodes: every score hodt reports goes through ``play_policy``.

A set of episodes is a seed purpose (``evaluation``, ``validation``), a seed and episode indices;
every method scored on the same set sees the identical layout, fading and traffic. The common
evaluation episode is ``evaluation.seed``'s; the report's held-out episodes have their own seed; a
fine-tuning run's validation episodes have the ``validation`` purpose (disjoint by construction).
"""

from __future__ import annotations

import gc
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from hodt.config import Config
from hodt.envs.traffic import PacketDelays
from hodt.evaluate.delays import delay_stats, per_episode_ms
from hodt.models.decision_transformer import DecisionTransformer
from hodt.models.dt_policy import DecisionTransformerPolicy, rollout_bytes, rollout_threads
from hodt.models.io import load_policy
from hodt.rollout import EpisodeResult, rollout
from hodt.scenarios import SCENARIOS, Scenario

OnSlot = Callable[[int], None] | None


def play_policy(env, policy, device, on_slot: OnSlot = None) -> EpisodeResult:
    """One batched episode of ``policy``; a decision transformer decides on one CPU thread
    (``rollout_threads``: its per-slot matmuls are too small to gain from more)."""
    if isinstance(policy, DecisionTransformerPolicy):
        with rollout_threads(device):
            return rollout(env, policy, on_slot)
    return rollout(env, policy, on_slot)


def play_model(model: DecisionTransformer, target_return: float, scenario: Scenario, config: Config,
               purpose: str, seed: int, episodes: Sequence, device, on_slot: OnSlot = None,
               use_cache: bool = True) -> EpisodeResult:
    """The DT greedy from ``target_return`` on the episodes, decoded as ``config.model`` says; the
    model's train/eval mode is kept."""
    env = scenario.make_env(config, purpose, seed, episodes, device)
    was_training = model.training
    policy = DecisionTransformerPolicy.for_config(model, target_return, config.model, use_cache=use_cache)
    result = play_policy(env, policy, device, on_slot)
    model.train(was_training)
    del env, policy
    gc.collect()  # the simulator's reference cycles: at 1,027 cells gigabytes the next batch needs
    return result


def evaluate_model(model: DecisionTransformer, config: Config, scenario_name: str, target_return: float,
                   device, use_cache: bool = True, purpose: str = "evaluation") -> dict:
    """Greedy rollout on the common evaluation episode(s) (``evaluation.seed`` under ``purpose``):
    mean per-agent return and delays."""
    evaluation, scenario = config.evaluation, SCENARIOS[scenario_name]
    result = joined([play_model(model, target_return, scenario, config, purpose, evaluation.seed, batch,
                                device, use_cache=use_cache)
                     for batch in dt_batches(model, scenario, config, evaluation.episodes)])
    return {"return": float(result.returns.mean()), **delay_stats(result.delays)}


def episode_batches(config: Config, scenario: Scenario, episodes: int, extra_bytes: int = 0) -> list[range]:
    """Episodes 0..episodes-1 in consecutive batches of at most ``evaluation.batch_gib`` estimated
    memory (the scenario's simulator per episode, plus ``extra_bytes`` per episode: a policy's)."""
    per_episode = (scenario.episode_bytes(config) if scenario.episode_bytes else 0) + extra_bytes
    size = episodes if per_episode == 0 else max(1, int(config.evaluation.batch_gib * 2**30 // per_episode))
    count = -(-episodes // size)  # as few batches as fit, of sizes within one of each other
    bounds = [episodes * i // count for i in range(count + 1)]
    return [range(start, end) for start, end in zip(bounds, bounds[1:], strict=False)]


def dt_batches(model: DecisionTransformer, scenario: Scenario, config: Config, episodes: int) -> list[range]:
    """``episode_batches`` for a DT's rollout, whose decisions (key/value cache, activations) are
    counted with each episode's simulator (as many agents as links where the memory is counted)."""
    agents = getattr(getattr(config, scenario.section), "num_links", 0) if scenario.episode_bytes else 0
    decisions = rollout_bytes(model.config, agents, use_cache=True) if agents else 0
    return episode_batches(config, scenario, episodes, decisions)


def joined(results: list[EpisodeResult]) -> EpisodeResult:
    """Consecutive batches of episodes as one result (what scoring reads: delays, returns, actions,
    the transmit counts), episode indices running on."""
    if len(results) == 1:
        return results[0]
    delays = PacketDelays.joined([r.delays for r in results])
    return EpisodeResult(delays, torch.cat([r.returns for r in results]),
                         torch.cat([r.actions for r in results], dim=1),
                         queued_slots=torch.cat([r.queued_slots for r in results]),
                         transmitting_slots=torch.cat([r.transmitting_slots for r in results]))


def episode_scores(played: EpisodeResult, episodes: int) -> dict:
    """Pooled mean/p90/p99 (ms) over every packet and deliveries (``delay_stats``), ``episodes``:
    each episode's mean delay (ms, every packet), and ``transmit_fraction``: the share of queued
    agent-slots the policy transmitted on."""
    return {**delay_stats(played.delays), "episodes": per_episode_ms(played.delays, episodes),
            "transmit_fraction": played.transmit_fraction}


def score_baseline(config: Config, scenario: Scenario, name: str, seed: int, episodes: int, device,
                   on_slot: OnSlot = None, purpose: str = "evaluation") -> dict:
    """Baseline ``name`` on episodes 0..episodes-1 of (``purpose``, ``seed``), episode by episode."""
    played = [play_baseline(config, scenario, name, seed, batch, device, on_slot, purpose)[0]
              for batch in episode_batches(config, scenario, episodes)]
    return episode_scores(joined(played), episodes)


def play_baseline(config: Config, scenario: Scenario, name: str, seed: int, episodes: Sequence, device,
                  on_slot: OnSlot = None, purpose: str = "evaluation"):
    """Baseline ``name`` on one batch of episodes: the result and the policy. The simulator lives
    only here, so a batch's memory is free before the next batch's is allocated."""
    env = scenario.make_env(config, purpose, seed, episodes, device)
    policy = scenario.make_policy(name, env, config, seed)
    result = play_policy(env, policy, device, on_slot)
    del env
    gc.collect()  # the simulator's reference cycles: at 1,027 cells gigabytes the next batch needs
    return result, policy


def play_run(model_path: Path, config: Config, seed: int, episodes: int, device,
             on_slot: OnSlot = None, purpose: str = "evaluation") -> EpisodeResult:
    """A trained DT (``model_path`` = its model.pt), greedy from its own target return, on episodes
    0..episodes-1 of (``purpose``, ``seed``) in the scenario it was trained for."""
    model, state = load_policy(model_path)
    scenario = SCENARIOS[state["scenario"]]
    batches = dt_batches(model, scenario, config, episodes)
    return joined([play_model(model.to(device), state["target_return"], scenario, config, purpose, seed,
                              batch, device, on_slot) for batch in batches])


def score_run(model_path: Path, config: Config, seed: int, episodes: int, device,
              on_slot: OnSlot = None, purpose: str = "evaluation") -> dict:
    """``play_run``, episode by episode."""
    return episode_scores(play_run(model_path, config, seed, episodes, device, on_slot, purpose), episodes)


def validation_returns(model: DecisionTransformer, config: Config, scenario_name: str, target_return: float,
                       keys: Sequence, device) -> list[float]:
    """The greedy policy's value on each validation episode (``keys``), as ``validation_values``."""
    played = play_model(model, target_return, SCENARIOS[scenario_name], config, "validation",
                        config.finetune.seed, keys, device)
    return validation_values(played.returns, played.delays, config.finetune.validation_cost)


def validation_values(returns: torch.Tensor, delays: PacketDelays, cost: str) -> list[float]:
    """Per episode (``returns``: (episodes, agents); ``delays``: theirs, numbered alike), higher is
    better: the per-agent mean return (``cost = return``), or minus the mean packet delay in ms,
    every packet counted (``delay``; 0 for an episode where no packet arrived)."""
    if cost == "return":
        return returns.double().mean(dim=-1).tolist()
    return [-(ms or 0.0) for ms in per_episode_ms(delays, returns.shape[0])]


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
