"""A pretrained DT against a reproduction's DT of the same chain, on the same episodes.

Meant for a pretraining run that differs from the reproduction's in its head, loss or dataset (e.g.
``--set pretrain.loss_weighting=backlog``): the run is scored
greedy and with hierarchical decoding at each tau on the development episodes (the reproduction's
held-out set, or the first ``--development-episodes`` of its seed), episode by episode against
the reproduction's DT and against the chain's teacher (their episodes come from the reproduction's
results.json; with ``--score-teacher`` the teacher is scored under the run's own baselines config,
e.g. a polished WMMSE), and the best decoding is named. The sealed test episodes are not touched:
a change worth testing is scored there by a reproduction that carries it, after its ledger line.
The run's last-epoch imitation measures are printed beside it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from hodt import config as configuration
from hodt.config import Config
from hodt.errors import run_script
from hodt.evaluate.scoring import score_baseline, score_run
from hodt.report.claims import paired_interval
from hodt.reproduce.pipeline import dataset_policy
from hodt.scenarios import SCENARIOS, load_config


def decoded(args, tau: float | None):
    overrides = configuration.parse_assignments(args.set)
    if tau is not None:
        overrides |= {"model.decoding": "hierarchical", "model.silence_threshold": tau}
    return load_config(args.preset, overrides, args.scenario)


def last_imitation(run: Path) -> dict:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    epochs = [row for row in rows if "imitation_queued_accuracy" in row]
    if not epochs:
        return {}
    return {k: v for k, v in epochs[-1].items() if k.startswith("imitation_") or k == "epoch"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run", type=Path, required=True, help="a `hodt pretrain --out` folder")
    parser.add_argument("--results", type=Path, required=True, help="the reproduction's results.json")
    parser.add_argument("--dt", default="dt_pretrained_expert", help="the reproduction's DT to compare with")
    parser.add_argument("--scenario", default="power")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.4, 0.5, 0.6, 0.7])
    parser.add_argument("--score-teacher", action="store_true",
                        help="score the teacher under the run's own baselines config (e.g. a polished "
                             "WMMSE) on the same episodes, instead of reading the reproduction's")
    parser.add_argument("--development-episodes", type=int,
                        help="development episodes 0..N-1 of the held-out seed (default: the "
                             "reproduction's); with another count the reproduction's DT has no scores on "
                             "them, so only the teacher (--score-teacher) is compared with")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a config field the run is played with, e.g. model.cap_return_to_go=true")
    parser.add_argument("--hierarchical-only", action="store_true",
                        help="leave greedy decoding out of the development grid")
    args = parser.parse_args()
    config = load_config(args.preset, {}, args.scenario)
    r = config.reproduce
    reference = json.loads(args.results.read_text())
    teacher = dataset_policy(config, SCENARIOS[args.scenario], args.dt.rpartition("_")[2])
    development = reference["held_out"]["methods"]
    episodes = args.development_episodes or r.held_out_episodes
    if episodes != r.held_out_episodes:
        if not args.score_teacher:
            parser.error("--development-episodes other than the reproduction's needs --score-teacher")
        development = {}
    if args.score_teacher:
        own = configuration.from_dict(Config, json.loads((args.run / "config.json").read_text())["config"])
        scenario = SCENARIOS[args.scenario]
        development = {**development, teacher: score_baseline(own, scenario, teacher, r.held_out_seed,
                                                              episodes, "cpu")}
    model = args.run / "model.pt"
    grid = []
    for tau in ([] if args.hierarchical_only else [None]) + args.thresholds:
        started = time.perf_counter()
        s = score_run(model, decoded(args, tau), r.held_out_seed, episodes, "cpu")
        name = "greedy" if tau is None else f"tau={tau}"
        grid.append({"decoding": name, "tau": tau, "mean_ms": s["mean_ms"],
                     "transmit_fraction": s["transmit_fraction"],
                     "vs_reference": (paired_interval(s["episodes"], development[args.dt]["episodes"])
                                      if args.dt in development else None),
                     "vs_teacher": paired_interval(s["episodes"], development[teacher]["episodes"]),
                     "seconds": time.perf_counter() - started})
        print(json.dumps({"set": "development", **grid[-1]}), flush=True)
    best = min(grid, key=lambda row: row["mean_ms"])
    summary = {
        "run": str(args.run), "dt": args.dt, "teacher": teacher, "best": best["decoding"],
        "imitation": last_imitation(args.run),
        "development": {"episodes": episodes,
                        "reference_ms": development[args.dt]["mean_ms"] if args.dt in development else None,
                        "teacher_ms": development[teacher]["mean_ms"], "grid": grid},
    }
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    sys.exit(run_script(main))
