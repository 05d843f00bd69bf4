"""Hierarchical decoding of a reproduction's DTs: transmit iff P(silent) < tau, then the most likely
nonzero action. Each tau is scored on the development episodes (the reproduction's held-out set)
against greedy decoding (from the reproduction's own held-out stage) and the teacher, episode by
episode, and the best tau is named; the sealed test episodes are not touched."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from hodt.errors import run_script
from hodt.evaluate.scoring import score_run
from hodt.report.claims import paired_interval
from hodt.reproduce.pipeline import DT_STAGES, dataset_policy, plan
from hodt.scenarios import SCENARIOS, load_config


def hierarchical(args, tau: float):
    return load_config(args.preset, {"model.decoding": "hierarchical", "model.silence_threshold": tau},
                       args.scenario)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--reproduction", type=Path, required=True, help="a `hodt reproduce --out` folder")
    parser.add_argument("--scenario", default="power")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--train-seed", type=int, default=0)
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.3, 0.4, 0.5, 0.6, 0.7])
    parser.add_argument("--dts", nargs="+", default=["dt_pretrained_expert", "dt_pretrained_medium"],
                        choices=list(DT_STAGES))
    args = parser.parse_args()
    config = load_config(args.preset, {}, args.scenario)
    stages = plan(config, args.scenario, args.train_seed, args.reproduction)
    r = config.reproduce
    development = json.loads((stages["held-out"].folder / "held_out.json").read_text())["methods"]
    results = []
    for name in args.dts:
        model = stages[DT_STAGES[name]].folder / "model.pt"
        teacher = dataset_policy(config, SCENARIOS[args.scenario], name.rpartition("_")[2])
        grid, episodes = [], {}
        for tau in args.thresholds:
            decoded = hierarchical(args, tau)
            started = time.perf_counter()
            s = score_run(model, decoded, r.held_out_seed, r.held_out_episodes, "cpu")
            episodes[tau] = s["episodes"]
            grid.append({"tau": tau, "mean_ms": s["mean_ms"], "transmit_fraction": s["transmit_fraction"],
                         "seconds": time.perf_counter() - started})
            print(json.dumps({"dt": name, "set": "development", **grid[-1]}), flush=True)
        best = min(grid, key=lambda row: row["mean_ms"])
        row = {
            "dt": name, "teacher": teacher, "tau": best["tau"],
            "development": {
                "greedy_ms": development[name]["mean_ms"], "grid": grid,
                "best_vs_greedy": paired_interval(episodes[best["tau"]], development[name]["episodes"]),
                "best_vs_teacher": paired_interval(episodes[best["tau"]], development[teacher]["episodes"]),
            },
        }
        results.append(row)
        print(json.dumps(row), flush=True)
    print(json.dumps({"reproduction": str(args.reproduction), "results": results}))


if __name__ == "__main__":
    sys.exit(run_script(main))
