"""Score trained policies and baselines on several held-out episodes, episode by episode.

The reproduction scores every method on one common evaluation episode, as the paper does. One
episode is one draw of layout, fading and traffic; this script asks whether a difference seen
there holds on others. Every method plays the same E episodes (evaluation purpose, ``--seed``,
indices 0..E-1, or ``--purpose test`` for the retired test seed 0; disjoint from every training,
exploration and validation episode by construction), and the table gives each episode's mean
packet delay, the delay pooled over all packets (what ``hodt evaluate --episodes E`` reports), and
the median over episodes of each
method's change against the reference (the first ``--run``).

Run:  uv run python research/held_out_episodes.py --seed 100 --episodes 8 \\
          --run pretrained=runs/pt_pa_medium --run finetuned=runs/ft_pa_medium \\
          [--baselines wmmse,delayed_wmmse]
The scenario and its config come from the first run's model.pt. The last line printed is one
JSON object with every number of the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hodt import config as configuration
from hodt.envs.seeding import check_not_sealed
from hodt.errors import run_script
from hodt.evaluate.scoring import compare, score_baseline, score_run
from hodt.models.io import load_policy
from hodt.report.claims import percent
from hodt.scenarios import SCENARIOS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", action="append", required=True, metavar="NAME=FOLDER",
                        help="a folder holding model.pt; repeat; the first is the reference")
    parser.add_argument("--baselines", default="", help="baseline methods, comma-separated")
    parser.add_argument("--seed", type=int, default=100, help="evaluation seed of the held-out episodes")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--purpose", default="evaluation", choices=["evaluation", "test"],
                        help="seed purpose: evaluation, or test for the retired test seed 0 (sealed test "
                             "seeds are refused)")
    args = parser.parse_args()
    check_not_sealed(args.purpose, args.seed)

    runs = {}
    for entry in args.run:  # every folder checked before the first minute of scoring
        name, sep, folder = entry.partition("=")
        if not sep or not (Path(folder) / "model.pt").is_file():
            parser.error(f"--run {entry}: expected NAME=FOLDER of a finished run (with model.pt)")
        runs[name] = folder
    _, first_state = load_policy(Path(next(iter(runs.values()))) / "model.pt")
    config = configuration.from_dict(configuration.Config, json.loads(first_state["config"]))
    scenario = SCENARIOS[first_state["scenario"]]

    table: dict[str, dict] = {}
    for name, folder in runs.items():
        table[name] = score_run(Path(folder) / "model.pt", config, args.seed, args.episodes, "cpu",
                                purpose=args.purpose)
    for name in filter(None, args.baselines.split(",")):
        table[name] = score_baseline(config, scenario, name, args.seed, args.episodes, "cpu",
                                     purpose=args.purpose)

    reference = table[next(iter(runs))]
    for row in table.values():
        row.update(compare(row, reference))

    header = " | ".join(f"ep {e}" for e in range(args.episodes))
    print(f"| method | {header} | pooled | median change vs {next(iter(runs))} | episodes better |")
    print("|---|" + "---:|" * (args.episodes + 3))
    for name, row in table.items():
        cells = " | ".join("n/a" if v is None else f"{v:.1f}" for v in row["episodes"])
        print(f"| {name} | {cells} | {row['mean_ms']:.1f} | {percent(row['median_change'])} | "
              f"{row['episodes_better']}/{row['episodes_compared']} |")
    print(json.dumps({"scenario": scenario.name, "seed": args.seed, "episodes": args.episodes,
                      "methods": table}))


if __name__ == "__main__":
    sys.exit(run_script(main))
