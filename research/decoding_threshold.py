"""Hierarchical decoding of a reproduction's DTs: transmit iff P(silent) < tau, then the most likely
nonzero action. tau is chosen on the development episodes (the reproduction's held-out set), then
the chosen tau and greedy decoding are compared once on the sealed test set, episode by episode.
Greedy's scores come from the reproduction's own held-out and test stages."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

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
    test = json.loads((stages["test"].folder / "test.json").read_text())["methods"]
    results = []
    for name in args.dts:
        model = stages[DT_STAGES[name]].folder / "model.pt"
        teacher = dataset_policy(config, SCENARIOS[args.scenario], name.rpartition("_")[2])
        grid = []
        for tau in args.thresholds:
            decoded = hierarchical(args, tau)
            started = time.perf_counter()
            s = score_run(model, decoded, r.held_out_seed, r.held_out_episodes, "cpu")
            grid.append({"tau": tau, "mean_ms": s["mean_ms"], "transmit_fraction": s["transmit_fraction"],
                         "seconds": time.perf_counter() - started})
            print(json.dumps({"dt": name, "set": "development", **grid[-1]}), flush=True)
        best = min(grid, key=lambda row: row["mean_ms"])
        decoded = hierarchical(args, best["tau"])
        on_test = score_run(model, decoded, r.test_seed, r.test_episodes, "cpu", purpose="test")
        row = {
            "dt": name, "teacher": teacher, "tau": best["tau"],
            "development": {"greedy_ms": development[name]["mean_ms"], "grid": grid},
            "test": {
                "greedy_ms": test[name]["mean_ms"], "hierarchical_ms": on_test["mean_ms"],
                "teacher_ms": test[teacher]["mean_ms"],
                "greedy_transmits": test[name]["transmit_fraction"],
                "hierarchical_transmits": on_test["transmit_fraction"],
                "hierarchical_vs_greedy": paired_interval(on_test["episodes"], test[name]["episodes"]),
                "greedy_vs_teacher": paired_interval(test[name]["episodes"], test[teacher]["episodes"]),
                "hierarchical_vs_teacher": paired_interval(on_test["episodes"], test[teacher]["episodes"]),
            },
        }
        results.append(row)
        print(json.dumps(row), flush=True)
    print(json.dumps({"reproduction": str(args.reproduction), "results": results}))


if __name__ == "__main__":
    main()
