"""Score fine-tuning runs as an improvement operator on development episodes, by the rule of
docs/finetuning.md ("The deciding experiment").

Each run's kept policy (``RUN/model.pt``) plays the same development episodes as its start (the
pretrained run it was fine-tuned from, read from ``RUN/config.json``) and as the teacher baseline.
Per run: the geometric-mean change of mean delay against the start and against the teacher with
their 95% bootstrap intervals, the one-sided paired t-test that it is worse than its start, and its
worst episode against the teacher. Per arm (the part of a run's name before ``/``): whether it meets
the rule's conditions 1-3 (not significantly worse than any start, no mean loss over seeds in a
chain, no episode above 2x the teacher). Every delay counts every packet, an undelivered one at its
age at the episode's end. Every policy plays under the config it was trained with (its decoding and
return-to-go conditioning); the teacher plays under the first run's config with the paper's
baselines (the global defaults), or with ``--teacher-set FIELD=VALUE`` (for example a polished
teacher).

Run:  uv run python research/improvement_operator.py --seed 100 --episodes 32 \\
          --run A0/medium-s0=runs/a0-medium-s0 --run A1/medium-s0=runs/a1-medium-s0 \\
          [--teacher delayed_wmmse] [--teacher-set baselines.wmmse_polish_sweeps=10] \\
          [--snapshot-of A0/medium-s0 --snapshots 40,80,120] [--merge improvement_operator.json]
A name's second part starts with its chain (``medium``, ``expert``). ``--snapshots`` scores a run's
snapshots (``RUN/snapshots/iteration_NNNN``) as well, each as a run of its own, for replaying a
selection rule. ``--merge`` adds the runs of an earlier output (same episodes) and reuses its
scores of the policies and, when it names the same teacher, of the teacher; every run is judged
again against this invocation's teacher, so that the arms are judged over every run so far.
The last line printed is one JSON object with every number.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
from scipy import stats

from hodt import config as configuration
from hodt.envs.seeding import check_not_sealed
from hodt.errors import run_script
from hodt.evaluate.scoring import score_baseline, score_run
from hodt.models.io import load_policy
from hodt.report.claims import paired_interval, percent
from hodt.scenarios import SCENARIOS

RUNAWAY = 2.0  # an episode above this multiple of the teacher's delay has run away (the rule's 3.)


def start_of(run: Path) -> Path:
    """The pretrained run a fine-tuning run started from."""
    source = json.loads((run / "config.json").read_text()).get("source", {})
    if "pretrained" not in source:
        raise SystemExit(f"{run}: config.json names no pretrained start (a run from scratch?)")
    return Path(source["pretrained"])


def judged(kept: list, start: list, teacher: list) -> dict:
    """The numbers of one run: kept against its start and against the teacher, episode by episode."""
    kept_, start_, teacher_ = (np.array(values, dtype=float) for values in (kept, start, teacher))
    ratios = np.log(kept_ / start_)
    # a run that kept its start plays its start's episodes exactly: no evidence of a loss
    worse = 1.0 if not ratios.any() else stats.ttest_1samp(ratios, 0.0, alternative="greater").pvalue
    return {"vs_start": paired_interval(kept_, start_), "vs_teacher": paired_interval(kept_, teacher_),
            "p_worse_than_start": float(worse), "worst_vs_teacher": float(np.max(kept_ / teacher_))}


def eligibility(runs: dict[str, dict]) -> dict[str, dict]:
    """Per arm, the rule's conditions 1-3 and the mean change against the teacher on medium starts."""
    arms: dict[str, dict] = {}
    for name, row in runs.items():
        arm, _, start = name.partition("/")
        arms.setdefault(arm, {}).setdefault(start.split("-")[0], []).append(row)
    verdicts = {}
    for arm, chains in arms.items():
        rows = [row for chain in chains.values() for row in chain]
        never_worse = all(row["p_worse_than_start"] >= 0.05 for row in rows)
        no_mean_loss = all(np.mean([row["vs_start"]["geometric"] for row in chain]) <= 0
                           for chain in chains.values())
        no_runaway = all(row["worst_vs_teacher"] <= RUNAWAY for row in rows)
        medium = [row["vs_teacher"]["geometric"] for row in chains.get("medium", [])]
        verdicts[arm] = {"never_worse": never_worse, "no_mean_loss": no_mean_loss, "no_runaway": no_runaway,
                         "eligible_1_to_3": never_worse and no_mean_loss and no_runaway,
                         "medium_vs_teacher": float(np.mean(medium)) if medium else None, "runs": len(rows)}
    return verdicts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", action="append", required=True, metavar="ARM/START=FOLDER",
                        help="a finished fine-tuning run; repeat")
    parser.add_argument("--teacher", default="delayed_wmmse", help="the baseline every run is judged against")
    parser.add_argument("--teacher-set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a baselines.* field the teacher plays with; repeat")
    parser.add_argument("--seed", type=int, default=100, help="evaluation seed of the development episodes")
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--snapshot-of", default=None, metavar="ARM/START",
                        help="a run whose snapshots to score")
    parser.add_argument("--snapshots", default="", help="iterations, comma-separated (e.g. 40,80,120)")
    parser.add_argument("--merge", type=Path, default=None, help="an earlier output to extend")
    args = parser.parse_args()
    check_not_sealed("evaluation", args.seed)
    earlier = _earlier(args.merge, args) if args.merge else {"runs": {}, "scored": {}}
    runs = {}
    for entry in args.run:  # every folder checked before the first minute of scoring
        name, sep, folder = entry.partition("=")
        if not sep or "/" not in name or not (Path(folder) / "model.pt").is_file():
            parser.error(f"--run {entry}: expected ARM/START=FOLDER of a finished run (with model.pt)")
        runs[name] = Path(folder)
    for iteration in filter(None, args.snapshots.split(",")):
        if args.snapshot_of not in runs:
            parser.error("--snapshots needs --snapshot-of naming one of the --run names")
        folder = runs[args.snapshot_of] / "snapshots" / f"iteration_{int(iteration):04d}"
        runs[f"{args.snapshot_of}@{int(iteration)}"] = folder
    scored: dict[str, list] = dict(earlier["scored"])

    def delays(model_path: Path) -> list:
        key = str(model_path.resolve())
        if key not in scored:
            played = score_run(model_path, trained_config(model_path), args.seed, args.episodes, "cpu")
            scored[key] = played["episodes"]
        return scored[key]

    first = next(iter(runs.values())) / "model.pt"
    teacher_config = teacher_config_of(trained_config(first), args.teacher_set)
    teacher = earlier.get("teacher_episodes") if _same_teacher(earlier, args) else score_baseline(
        teacher_config, SCENARIOS[load_policy(first)[1]["scenario"]], args.teacher, args.seed, args.episodes,
        "cpu")["episodes"]
    pairs = {name: (Path(row["folder"]), Path(row["start"])) for name, row in earlier["runs"].items()}
    pairs |= {name: (folder, start_of(runs[name.partition("@")[0]])) for name, folder in runs.items()}
    table = {name: {"folder": str(folder), "start": str(start),
                    **judged(delays(folder / "model.pt"), delays(start / "model.pt"), teacher)}
             for name, (folder, start) in pairs.items()}
    print(f"| run | vs start | p(worse than start) | vs {args.teacher} | worst episode vs {args.teacher} |")
    print("|---|---:|---:|---:|---:|")
    for name, row in table.items():
        low, high = row["vs_teacher"]["ci95"]
        print(f"| {name} | {percent(row['vs_start']['geometric'])} | {row['p_worse_than_start']:.3f} | "
              f"{percent(row['vs_teacher']['geometric'])} [{percent(low)}, {percent(high)}] | "
              f"{row['worst_vs_teacher']:.2f}x |")
    verdicts = eligibility({name: row for name, row in table.items() if "@" not in name})
    print(json.dumps({"seed": args.seed, "episodes": args.episodes, "teacher": args.teacher,
                      "teacher_set": sorted(args.teacher_set), "teacher_episodes": teacher, "runs": table,
                      "arms": verdicts, "scored": scored}))


def _earlier(path: Path, args) -> dict:
    """An earlier output of this script (its JSON, or the whole output), refused when it scored other
    episodes."""
    text = path.read_text().strip()
    try:
        earlier = json.loads(text)  # the JSON file
    except json.JSONDecodeError:
        earlier = json.loads(text.splitlines()[-1])  # or a saved output, whose last line it is
    for key in ("seed", "episodes"):
        if earlier.get(key) != getattr(args, key):
            raise SystemExit(f"--merge {path}: its {key} is {earlier.get(key)!r}, not {getattr(args, key)!r}")
    return earlier


def _same_teacher(earlier: dict, args) -> bool:
    """Whether an earlier output's teacher episodes are this invocation's teacher's."""
    return ("teacher_episodes" in earlier and earlier.get("teacher") == args.teacher
            and earlier.get("teacher_set", []) == sorted(args.teacher_set))


def trained_config(model_path: Path) -> configuration.Config:
    """The config a policy was trained with (its decoding and conditioning are part of it)."""
    _, state = load_policy(model_path)
    return configuration.from_dict(configuration.Config, json.loads(state["config"]))


def teacher_config_of(config: configuration.Config, settings: list[str]) -> configuration.Config:
    """``config`` with the paper's baselines (the global defaults, whatever the scenario's), then each
    ``baselines.FIELD=VALUE`` of ``settings``."""
    config = dataclasses.replace(config, baselines=type(config.baselines)())
    for setting in settings:
        path, sep, value = setting.partition("=")
        if not sep or not path.startswith("baselines."):
            raise SystemExit(f"--teacher-set {setting}: expected baselines.FIELD=VALUE")
        config = configuration.override(config, path, value)
    return config


if __name__ == "__main__":
    sys.exit(run_script(main))
