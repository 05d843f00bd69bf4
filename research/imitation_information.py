"""How much of the power imitation gap is information the agents do not observe?

Ideal WMMSE decides every slot on the current gain of every link. An agent observes its own
current direct gain, its backlog, and last slot's power, interference-plus-noise and rate, and the
same five numbers from each neighbor (paper Sec. III-A); this slot's cross gains it never sees.
Memoryless imitators, one MLP per input set, learn the teacher's action on the queued agent-slots
of training episodes (``dataset`` seeds, as a dataset is collected) and are scored on held-out
development episodes (``evaluation`` purpose, ``reproduce.held_out_seed``; never the test set):

  local   X_t, the DT's input for one slot, scaled as the DT scales it
  cross   X_t and this slot's gains between the agent and each neighbor, both directions: what the
          neighbors would have to share for the agent to see the interference it causes and suffers
  global  X_t, the gains from every transmitter to the agent's receiver and from its transmitter to
          every receiver, every backlog and which agent it is: the teacher's whole input

Each imitator is scored teacher-forced (on the teacher's states: ``hodt.evaluate.imitation``) and
played by every agent (greedy and hierarchical decoding at each ``--thresholds`` tau): mean delay
beside the teacher's on the same episodes. ``cross`` and ``global`` read the simulator's current
gains: probes of what the missing information is worth, not deployable policies.

Run:  uv run python research/imitation_information.py [--train-episodes 10] [--episodes 8]
          [--teacher wmmse|delayed_wmmse] [--set baselines.wmmse_polish_sweeps=10]
The last line printed is one JSON object with every number.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

from hodt.baselines.policy import LocalPolicy, act
from hodt.baselines.power import make_power_policy
from hodt.config import load, parse_assignments
from hodt.envs.power import PowerEnv
from hodt.evaluate.delays import delay_stats
from hodt.evaluate.imitation import imitation_metrics
from hodt.models.decision_transformer import FeatureScaler
from hodt.models.dt_policy import decide
from hodt.rollout import rollout

INPUTS = ("local", "cross", "global")


def log_gain(gain: torch.Tensor) -> torch.Tensor:
    return torch.log10(gain.clamp(min=1e-30))


def privileged(env: PowerEnv, inputs: str) -> torch.Tensor:
    """This slot's extra inputs (E, K, n) for ``inputs`` (none for ``local``), unscaled; NaN in a
    padded neighbor's place."""
    E, K = env.backlog.shape
    gain = env.gain.float()  # (E, K, K): transmitter j -> receiver k
    if inputs == "local":
        return gain.new_zeros(E, K, 0)
    if inputs == "cross":
        index = env.neighbor_index.clamp(min=0)  # (E, K, N)
        padded = ~env.neighbor_mask
        rows = torch.arange(K).view(1, K, 1).expand_as(index)
        episodes = torch.arange(E).view(E, 1, 1).expand_as(index)
        incoming = log_gain(gain[episodes, index, rows])  # a neighbor's transmitter -> my receiver
        outgoing = log_gain(gain[episodes, rows, index])  # my transmitter -> a neighbor's receiver
        return torch.cat([incoming, outgoing], dim=-1).masked_fill(padded.repeat(1, 1, 2), float("nan"))
    incoming = log_gain(gain.transpose(1, 2))  # [e, k, j] = gain j -> k
    outgoing = log_gain(gain)  # [e, k, j] = gain k -> j
    backlogs = torch.log1p(env.backlog.float() / env.traffic.packet_bits).unsqueeze(1).expand(E, K, K)
    identity = torch.eye(K).expand(E, K, K)
    return torch.cat([incoming, outgoing, backlogs, identity], dim=-1)


class Recording(LocalPolicy):
    """The teacher, recording each slot's observation, extra inputs, action and queued agents."""

    def __init__(self, env: PowerEnv, teacher):
        self.env, self.teacher = env, teacher
        self.slots: list[dict] = []

    def act(self, observation):
        action = act(self.teacher, self.env, observation)
        self.slots.append({
            "own": observation.own.float(), "neighbors": observation.neighbors.float(),
            "mask": observation.neighbor_mask,
            **{name: privileged(self.env, name) for name in INPUTS[1:]},
            "action": action, "queued": self.env.backlog > 0,
        })
        return action


def teacher_episodes(config, teacher: str, purpose: str, seed: int, episodes: int) -> tuple[dict, float, int]:
    """The teacher's slots on ``episodes`` episodes, stacked (T, E, K, ...), its mean delay and the
    number of actions."""
    env = PowerEnv(config.power, purpose, seed, range(episodes))
    recording = Recording(env, make_power_policy(teacher, env, config.baselines))
    played = rollout(env, recording)
    slots = {key: torch.stack([s[key] for s in recording.slots]) for key in recording.slots[0]}
    return slots, delay_stats(played.delays)["mean_ms"], env.num_actions


class Inputs:
    """Features of one input set: the DT's scaled X_t, then the extra inputs standardized."""

    def __init__(self, name: str, train: dict):
        self.name = name
        self.scaler = FeatureScaler(train["own"].shape[-1], train["neighbors"].shape[-1])
        self.scaler.fit(train["own"], train["neighbors"][train["mask"]], torch.tensor([1.0]))
        extra = self.extra(train).flatten(0, -2)  # statistics over real entries only
        self.mean = extra.nanmean(0).nan_to_num(0.0)
        self.std = (extra - self.mean).square().nanmean(0).sqrt().nan_to_num(1.0).clamp(min=1e-3)

    def extra(self, slots: dict) -> torch.Tensor:
        if self.name == "local":
            return slots["own"].new_zeros(*slots["own"].shape[:-1], 0)
        return slots[self.name]

    def __call__(self, slots: dict) -> torch.Tensor:
        x = self.scaler(slots["own"], slots["neighbors"], slots["mask"])
        extra = ((self.extra(slots) - self.mean) / self.std).nan_to_num(0.0)  # padded: 0, the mean
        return torch.cat([x, extra], dim=-1)


def train_imitator(x: torch.Tensor, y: torch.Tensor, num_actions: int, epochs: int, seed: int) -> nn.Module:
    """An MLP (2 x 256, GELU) fitted by cross-entropy on rows x (n, d), labels y (n,)."""
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(x.shape[1], 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(),
                          nn.Linear(256, num_actions))
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    steps = epochs * -(-len(x) // 1024)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        for batch in torch.randperm(len(x), generator=generator).split(1024):
            loss = F.cross_entropy(model(x[batch]), y[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            schedule.step()
    return model.eval()


class Imitator(LocalPolicy):
    """Every agent acts by the MLP on its inputs of this slot (extra inputs from the simulator)."""

    def __init__(self, env: PowerEnv, model: nn.Module, inputs: Inputs, decoding: str, threshold: float):
        self.env, self.model, self.inputs = env, model, inputs
        self.decoding, self.threshold = decoding, threshold

    def act(self, observation):
        slots = {"own": observation.own.float(), "neighbors": observation.neighbors.float(),
                 "mask": observation.neighbor_mask}
        if self.inputs.name != "local":
            slots[self.inputs.name] = privileged(self.env, self.inputs.name)
        with torch.no_grad():
            return decide(self.model(self.inputs(slots)), self.decoding, self.threshold)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train-episodes", type=int, default=10,
                        help="training episodes (the paper's dataset: 10)")
    parser.add_argument("--episodes", type=int, default=8, help="development episodes scored")
    parser.add_argument("--teacher", default="wmmse", choices=["wmmse", "delayed_wmmse"])
    parser.add_argument("--train-seed", type=int, default=0)
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--thresholds", type=float, nargs="*", default=[0.5, 0.6])
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    args = parser.parse_args()
    config = load(overrides=parse_assignments(args.set))
    dev_seed = config.reproduce.held_out_seed
    started = time.perf_counter()
    train, _, num_actions = teacher_episodes(config, args.teacher, "dataset", args.train_seed,
                                             args.train_episodes)
    dev, teacher_ms, _ = teacher_episodes(config, args.teacher, "evaluation", dev_seed, args.episodes)
    print(f"{args.teacher}: {args.train_episodes} training and {args.episodes} development episodes "
          f"in {time.perf_counter() - started:.0f} s; the teacher there: {teacher_ms:.1f} ms",
          flush=True)
    results = {"teacher": args.teacher, "train_episodes": args.train_episodes, "episodes": args.episodes,
               "development_seed": dev_seed, "overrides": args.set, "teacher_mean_ms": teacher_ms}
    for name in INPUTS:
        inputs = Inputs(name, train)
        queued = train["queued"]
        model = train_imitator(inputs(train)[queued], train["action"][queued], num_actions, args.epochs,
                               args.train_seed)
        with torch.no_grad():
            predicted = decide(model(inputs(dev)))
        forced = imitation_metrics(predicted, dev["action"], dev["queued"])
        row = {"inputs": inputs(train).shape[-1], "teacher_forced": forced}
        for decoding, threshold in [("greedy", 0.5)] + [("hierarchical", t) for t in args.thresholds]:
            env = PowerEnv(config.power, "evaluation", dev_seed, range(args.episodes))
            played = rollout(env, Imitator(env, model, inputs, decoding, threshold))
            ms = delay_stats(played.delays)["mean_ms"]
            key = "greedy" if decoding == "greedy" else f"tau_{threshold}"
            row[key] = {"mean_ms": ms, "vs_teacher": None if ms is None else ms / teacher_ms - 1}
        results[name] = row
        plays = "  ".join(f"{k} {v['mean_ms']:.1f} ms ({v['vs_teacher']:+.1%})" for k, v in row.items()
                          if isinstance(v, dict) and "mean_ms" in v and v["mean_ms"] is not None)
        print(f"{name:6s} ({row['inputs']} inputs): queued accuracy {forced['queued_accuracy']:.1%}, "
              f"silent/transmit errors {forced['silent_when_teacher_transmits']:.1%}/"
              f"{forced['transmit_when_teacher_silent']:.1%}, level errors {forced['level_errors']:.1%}; "
              f"played: {plays}", flush=True)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
