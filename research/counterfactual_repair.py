"""Which of a decision transformer's errors cost delay? Its own play, one kind of error corrected.

A trained DT plays the common evaluation episode (or the given ones) while its dataset's teacher
decides on the same state at every slot. On a queued slot (an empty queue is silent whatever the
action) where the two disagree, the error is about *whether* to transmit (one of them silent) or
about *how* (both transmit, different power levels or beams). Six plays, one batched episode each:

  dt        the DT's own actions
  transmit  the DT's actions, the teacher's where the two disagree on whether to transmit
  missed    the same, only where the DT is silent and the teacher transmits
  extra     the same, only where the DT transmits and the teacher is silent
  levels    the DT's actions, the teacher's where both transmit with different actions
  teacher   the teacher alone

``missed`` and ``extra`` split ``transmit`` by the direction of the error.

The DT's context holds the actions played. Each DT play reports its mean delay, the share of the
gap dt - teacher it closes, and the imitation measures (``hodt.evaluate.imitation``) of the DT's
proposals against the teacher's on the states it visited.

Run:  uv run python research/counterfactual_repair.py --run RUN [--seed S --episodes N]
      [--teacher NAME] [--set model.decoding=hierarchical ...]
The last line printed is one JSON object with every number.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from hodt import config as configuration
from hodt.baselines.policy import LocalPolicy, act
from hodt.errors import run_script
from hodt.evaluate.delays import delay_stats
from hodt.evaluate.imitation import imitation_metrics
from hodt.models.dt_policy import DecisionTransformerPolicy, rollout_threads
from hodt.models.io import load_policy
from hodt.rollout import rollout
from hodt.scenarios import SCENARIOS

REPAIRS = ("dt", "transmit", "missed", "extra", "levels")


class Repaired(LocalPolicy):
    """The DT's action, replaced by the teacher's where ``repair`` says; records both, and which
    agents had packets queued, slot by slot."""

    def __init__(self, dt: DecisionTransformerPolicy, teacher, env, repair: str):
        self.dt, self.teacher, self.env, self.repair = dt, teacher, env, repair
        self.seen: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def act(self, observation):
        proposed = self.dt.act(observation)
        target = act(self.teacher, self.env, observation)
        queued = self.env.backlog > 0
        self.seen.append((proposed, target, queued))
        wrong = queued & (proposed != target)
        whether = (proposed == 0) != (target == 0)
        fix = {"dt": torch.zeros_like(wrong), "transmit": wrong & whether, "levels": wrong & ~whether,
               "missed": wrong & whether & (proposed == 0), "extra": wrong & whether & (target == 0)}
        played = torch.where(fix[self.repair], target, proposed)
        self.dt.played(played)
        return played

    def record(self, reward):
        self.dt.record(reward)


def play(model, state, config, make_env_and_teacher, repair: str) -> dict:
    """One DT play with ``repair``: its mean delay and the imitation measures of its proposals."""
    env, teacher = make_env_and_teacher()
    dt = DecisionTransformerPolicy.for_config(model, state["target_return"], config.model)
    policy = Repaired(dt, teacher, env, repair)
    with rollout_threads("cpu"):
        played = rollout(env, policy)
    proposed, target, queued = (torch.stack(column) for column in zip(*policy.seen, strict=True))
    return {"mean_ms": delay_stats(played.delays)["mean_ms"], **imitation_metrics(proposed, target, queued)}


def describe(repair: str, row: dict) -> str:
    delay = "no packet delivered" if row["mean_ms"] is None else f"{row['mean_ms']:.1f} ms"
    return (f"{repair:9s} {delay}  queued accuracy {row['queued_accuracy']:.1%}  "
            f"silent/transmit errors {row['silent_when_teacher_transmits']:.1%}/"
            f"{row['transmit_when_teacher_silent']:.1%}  level errors {row['level_errors']:.1%}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="a pretrain or finetune run folder")
    parser.add_argument("--seed", type=int, help="evaluation seed (default: the run's, the common episode)")
    parser.add_argument("--episodes", type=int, help="evaluation episodes 0..N-1 (default: the run's)")
    parser.add_argument("--teacher", help="the teacher (default: the behavior policy of the run's dataset)")
    parser.add_argument("--set", action="append", default=[], help="override a config field, FIELD=VALUE")
    args = parser.parse_args()
    model, state = load_policy(args.run / "model.pt")
    config = configuration.from_dict(configuration.Config, json.loads(state["config"]))
    for path, value in configuration.parse_assignments(args.set).items():
        config = configuration.override(config, path, value)
    configuration.validate(config)
    scenario = SCENARIOS[state["scenario"]]
    seed = config.evaluation.seed if args.seed is None else args.seed
    episodes = range(config.evaluation.episodes if args.episodes is None else args.episodes)
    teacher_name = args.teacher or state["dataset_policy"]

    def env_and_teacher():
        env = scenario.make_env(config, "evaluation", seed, episodes, "cpu")
        return env, scenario.make_policy(teacher_name, env, config, seed)

    env, teacher = env_and_teacher()
    teacher_ms = delay_stats(rollout(env, teacher).delays)["mean_ms"]
    results = {"run": str(args.run), "scenario": scenario.name, "teacher": teacher_name, "seed": seed,
               "episodes": len(episodes), "decoding": config.model.decoding,
               "silence_threshold": config.model.silence_threshold, "teacher_mean_ms": teacher_ms}
    print(f"{teacher_name} (teacher): {teacher_ms} ms", flush=True)
    for repair in REPAIRS:
        results[repair] = play(model, state, config, env_and_teacher, repair)
        print(describe(repair, results[repair]), flush=True)
    delays = {repair: results[repair]["mean_ms"] for repair in REPAIRS}
    known = teacher_ms is not None and None not in delays.values() and delays["dt"] != teacher_ms
    for repair in REPAIRS[1:]:
        closed = (delays["dt"] - delays[repair]) / (delays["dt"] - teacher_ms) if known else None
        results[repair]["gap_closed"] = closed
        print(f"correcting {repair} errors closes {'-' if closed is None else f'{closed:.0%}'} of the gap")
    print(json.dumps(results))


if __name__ == "__main__":
    sys.exit(run_script(main))
