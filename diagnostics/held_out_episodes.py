"""Score trained policies and baselines on several held-out episodes, episode by episode.

The reproduction scores every method on one common evaluation episode, as the paper does. One
episode is one draw of layout, fading and traffic; this script asks whether a difference seen
there holds on others. Every method plays the same E episodes (evaluation purpose, ``--seed``,
indices 0..E-1; disjoint from every training, exploration and validation episode by
construction), and the table gives each episode's mean packet delay, the delay pooled over all
packets (what ``hodt evaluate --episodes E`` reports), and the median over episodes of each
method's change against the reference (the first ``--run``).

Run:  uv run python diagnostics/held_out_episodes.py --seed 100 --episodes 8 \\
          --run pretrained=runs/pt_pa_medium --run finetuned=runs/ft_pa_medium \\
          [--baselines wmmse,delayed_wmmse]
The scenario and its config come from the first run's model.pt. The last line printed is one
JSON object with every number of the table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from hodt import config as configuration
from hodt.evaluate.rollout import rollout
from hodt.models.dt_policy import DecisionTransformerPolicy, rollout_threads
from hodt.scenarios import SCENARIOS
from hodt.train.pretrain import load_policy


def scores(delays, episodes: int) -> dict:
    """Each episode's mean delay (ms; None where nothing was delivered) and the pooled mean."""
    ms = delays.delay_s.double() * 1e3
    per_episode = [ms[delays.episode == e] for e in range(episodes)]
    return {"episodes": [float(m.mean()) if m.numel() else None for m in per_episode],
            "pooled": float(ms.mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", action="append", required=True, metavar="NAME=FOLDER",
                        help="a folder holding model.pt; repeat; the first is the reference")
    parser.add_argument("--baselines", default="", help="baseline methods, comma-separated")
    parser.add_argument("--seed", type=int, default=100, help="evaluation seed of the held-out episodes")
    parser.add_argument("--episodes", type=int, default=8)
    args = parser.parse_args()

    runs = dict(entry.split("=", 1) for entry in args.run)
    _, first_state = load_policy(Path(next(iter(runs.values()))) / "model.pt")
    config = configuration.from_dict(configuration.Config, json.loads(first_state["config"]))
    scenario = SCENARIOS[first_state["scenario"]]

    def env():
        return scenario.make_env(config, "evaluation", args.seed, range(args.episodes), "cpu")

    table: dict[str, dict] = {}
    with rollout_threads("cpu"), torch.no_grad():
        for name, folder in runs.items():
            model, state = load_policy(Path(folder) / "model.pt")
            result = rollout(env(), DecisionTransformerPolicy(model, state["target_return"]))
            table[name] = scores(result.delays, args.episodes)
        for name in filter(None, args.baselines.split(",")):
            e = env()
            result = rollout(e, scenario.make_policy(name, e, config, args.seed))
            table[name] = scores(result.delays, args.episodes)

    reference = np.array(table[next(iter(runs))]["episodes"], dtype=float)
    for row in table.values():
        change = np.array(row["episodes"], dtype=float) / reference - 1
        row["median_change"] = float(np.nanmedian(change))
        row["episodes_better"] = int(np.sum(change < 0))

    header = " | ".join(f"ep {e}" for e in range(args.episodes))
    print(f"| method | {header} | pooled | median change vs {next(iter(runs))} | episodes better |")
    print("|---|" + "---:|" * (args.episodes + 3))
    for name, row in table.items():
        cells = " | ".join("n/a" if v is None else f"{v:.1f}" for v in row["episodes"])
        print(f"| {name} | {cells} | {row['pooled']:.1f} | {100 * row['median_change']:+.1f}% | "
              f"{row['episodes_better']}/{args.episodes} |")
    print(json.dumps({"scenario": scenario.name, "seed": args.seed, "episodes": args.episodes,
                      "methods": table}))


if __name__ == "__main__":
    main()
