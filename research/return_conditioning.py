"""What a pretrained DT conditions on in heavy episodes, with and without the capped target.

The paper's rollout starts every agent's target at the dataset's top-quartile episode return and
subtracts each reward; where rewards are never positive (power allocation) an agent whose
neighborhood costs more than that is soon conditioned on a target above every return-to-go of the
training data. For each episode (evaluation purpose, ``--seed``, ``--episodes`` indices) this plays
the DT plain, capped (``model.cap_return_to_go``) and capped with the extrapolated target
(``model.extrapolate_return_to_go``), and prints its mean delay, the mean delay of its worst-served
link, the share of agent-slots conditioned above the data's largest return-to-go
(``FeatureScaler.return_ceiling``) and, extrapolating, the share conditioned on the pace of the
rewards so far rather than on the target; with ``--teacher`` the teacher's beside it.

Run:  uv run python research/return_conditioning.py --run RUN --seed 100 --episodes 17 5 1 \\
          --teacher delayed_wmmse --set model.decoding=hierarchical --set model.silence_threshold=0.6
The last line printed is one JSON object with every number.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from hodt import config as configuration
from hodt.config import Config
from hodt.envs.traffic import PacketDelays
from hodt.errors import run_script
from hodt.evaluate.scoring import play_baseline, play_policy
from hodt.models.dt_policy import DecisionTransformerPolicy
from hodt.models.io import load_policy
from hodt.scenarios import SCENARIOS


class Recording(DecisionTransformerPolicy):
    """Keeps the target (E, K) each slot's decision was conditioned on."""

    def _decide(self, *tensors):
        action = super()._decide(*tensors)
        self.targets.append(self.remaining.clone())
        self.paced.append(self.remaining < self.target)
        return action


def by_episode(delays: PacketDelays, episodes: int) -> list[dict]:
    """Each episode's mean delay and its worst link's (ms)."""
    ms = delays.delay_s.double() * 1e3
    rows = []
    for e in range(episodes):
        mine = delays.episode == e
        links = delays.link[mine]
        worst = max(float(ms[mine][links == k].mean()) for k in links.unique())
        rows.append({"mean_ms": float(ms[mine].mean()), "worst_link_ms": worst})
    return rows


def play_dt(model, state, config: Config, seed: int, episodes: list[int], cap: bool,
            extrapolate: bool = False) -> list[dict]:
    m = config.model
    env = SCENARIOS[state["scenario"]].make_env(config, "evaluation", seed, episodes, "cpu")
    policy = Recording(model, state["target_return"], decoding=m.decoding,
                       silence_threshold=m.silence_threshold, cap_return=cap, extrapolate_return=extrapolate)
    policy.targets, policy.paced = [], []
    played = play_policy(env, policy, "cpu")
    above = (torch.stack(policy.targets) > model.scaler.return_ceiling).double().mean(dim=(0, 2))
    paced = torch.stack(policy.paced).double().mean(dim=(0, 2))
    return [{**row, "conditioned_above_data": float(share), "conditioned_on_pace": float(pace)}
            for row, share, pace in zip(by_episode(played.delays, len(episodes)), above, paced, strict=True)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="a pretraining run folder (model.pt)")
    parser.add_argument("--seed", type=int, default=100, help="evaluation seed")
    parser.add_argument("--episodes", type=int, nargs="+", required=True, help="episode indices")
    parser.add_argument("--teacher", help="a baseline to play on the same episodes")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a field of the run's config")
    args = parser.parse_args()
    model, state = load_policy(args.run / "model.pt")
    config = configuration.from_dict(Config, json.loads(state["config"]))
    for path, value in configuration.parse_assignments(args.set).items():
        config = configuration.override(config, path, value)
    configuration.validate(config)
    plays = {"plain": {"cap": False}, "capped": {"cap": True},
             "extrapolated": {"cap": True, "extrapolate": True}}
    out = {name: play_dt(model, state, config, args.seed, args.episodes, **how)
           for name, how in plays.items()}
    if args.teacher:
        played, _ = play_baseline(config, SCENARIOS[state["scenario"]], args.teacher, args.seed,
                                  args.episodes, "cpu")
        out[args.teacher] = by_episode(played.delays, len(args.episodes))
    print("| episode | " + " | ".join(f"{name}: mean / worst link (ms)" for name in out)
          + " | conditioned above the data, plain / capped | conditioned on the pace, extrapolated |")
    print("|---" * (len(out) + 3) + "|")
    for i, e in enumerate(args.episodes):
        cells = [f"{rows[i]['mean_ms']:.1f} / {rows[i]['worst_link_ms']:.0f}" for rows in out.values()]
        shares = " / ".join(f"{out[name][i]['conditioned_above_data']:.0%}" for name in ("plain", "capped"))
        paced = out["extrapolated"][i]["conditioned_on_pace"]
        print(f"| {e} | " + " | ".join(cells) + f" | {shares} | {paced:.0%} |")
    print(json.dumps({"run": str(args.run), "seed": args.seed, "episodes": args.episodes, **out}))


if __name__ == "__main__":
    sys.exit(run_script(main))
