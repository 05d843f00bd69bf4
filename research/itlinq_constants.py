"""ITLinQ's constants (M, eta) on the development episodes: mean delay and the share of queued
links it lets transmit, over a grid, beside full power (docs/model.md, "Baselines")."""

from __future__ import annotations

import argparse
import json
import time

from hodt.evaluate.scoring import score_baseline
from hodt.scenarios import SCENARIOS, load_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--seed", type=int, default=100, help="development seed (evaluation purpose)")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--m-db", type=float, nargs="+", default=[-10, -5, 0, 5, 10, 15, 20, 25])
    parser.add_argument("--eta", type=float, nargs="+", default=[0.5, 0.7, 1.0])
    args = parser.parse_args()
    scenario = SCENARIOS["power"]
    rows = []

    def score(name, overrides):
        config = load_config(args.preset, overrides, "power")
        started = time.perf_counter()
        s = score_baseline(config, scenario, name, args.seed, args.episodes, "cpu")
        row = {"method": name, **{k.split(".")[-1]: v for k, v in overrides.items()},
               "mean_ms": s["mean_ms"], "p99_ms": s["p99_ms"], "undelivered": s["undelivered"],
               "transmit_fraction": s["transmit_fraction"], "seconds": time.perf_counter() - started}
        rows.append(row)
        print(json.dumps(row), flush=True)

    score("full_power", {})
    for eta in args.eta:
        for m_db in args.m_db:
            score("itlinq", {"baselines.itlinq_m_db": m_db, "baselines.itlinq_eta": eta})
    best = min((r for r in rows if r["method"] == "itlinq"), key=lambda r: r["mean_ms"])
    print(json.dumps({"full_power_ms": rows[0]["mean_ms"], "best": best}))


if __name__ == "__main__":
    main()
