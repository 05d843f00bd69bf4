"""Pretrained DTs of several training seeds against their teacher on the sealed test set.

For each seed (the last line ``research/action_head.py`` printed for it, ``--runs``): the DT's pooled
mean delay against the teacher's (both over every delivered packet of the 16 test episodes), the
paired mean change per episode with its 95% bootstrap interval, and the median change per episode.
Then the mean of each over seeds with a Student-t 95% half-width (``hodt.reproduce.sweep.interval``).
The teacher's episodes come from a results.json scored under the same baselines config as the
datasets (``--teacher-results``, e.g. the reproduction made with that config).

With ``--against``, each seed's DT is also compared, episode by episode, with the same seed's DT
of another pretraining (e.g. the same datasets without a change).

Run:  uv run python research/imitation_seeds.py --teacher-results OUT/results.json --runs A.jsonl B.jsonl
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hodt.errors import run_script
from hodt.report.claims import paired_interval
from hodt.reproduce.sweep import interval


def last_line(path: Path) -> dict:
    return json.loads([line for line in path.read_text().splitlines() if line.strip()][-1])


def seed_row(run: dict, teacher: dict) -> dict:
    paired = paired_interval(run["test"]["episodes"], teacher["episodes"])
    return {"run": run["run"], "kept": run["kept"], "ms": run["test"]["ms"], "teacher_ms": teacher["mean_ms"],
            "pooled": run["test"]["ms"] / teacher["mean_ms"] - 1, **paired}


def pct(value: float) -> str:
    return f"{100 * value:+.1f}%"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--teacher-results", type=Path, required=True,
                        help="a results.json whose test set has the teacher scored as the datasets were")
    parser.add_argument("--runs", type=Path, nargs="+", required=True, help="research/action_head.py outputs")
    parser.add_argument("--against", type=Path, nargs="+",
                        help="the same seeds' outputs of another pretraining, in the same order: each "
                             "seed's DT also against that one, episode by episode")
    args = parser.parse_args()
    if args.against and len(args.against) != len(args.runs):
        parser.error(f"--against needs one output per --runs entry ({len(args.runs)}), "
                     f"got {len(args.against)}")
    test = json.loads(args.teacher_results.read_text())["test"]["methods"]
    rows = []
    for path in args.runs:
        run = last_line(path)
        rows.append(seed_row(run, test[run["teacher"]]))
        r = rows[-1]
        print(f"{path.name}: {r['kept']}, {r['ms']:.1f} ms against {r['teacher_ms']:.1f}; {changes(r)}")
    over = over_seeds(rows, "over seeds")
    summary = {"seeds": rows, "over_seeds": over}
    if args.against:
        summary["against"] = against_rows(args.runs, args.against)
    print(json.dumps(summary))


def against_rows(runs: list[Path], others: list[Path]) -> dict:
    """Each seed's test episodes against the other pretraining's same seed, then over seeds."""
    rows = []
    for path, other_path in zip(runs, others, strict=True):
        run, other = last_line(path)["test"], last_line(other_path)["test"]
        rows.append({"ms": run["ms"], "other_ms": other["ms"], "pooled": run["ms"] / other["ms"] - 1,
                     **paired_interval(run["episodes"], other["episodes"])})
        print(f"{path.name} against {other_path.name}: {rows[-1]['ms']:.1f} ms against "
              f"{rows[-1]['other_ms']:.1f}; {changes(rows[-1])}")
    return {"seeds": rows, "over_seeds": over_seeds(rows, "against, over seeds")}


def changes(row: dict) -> str:
    return (f"pooled {pct(row['pooled'])}, geometric mean per episode {pct(row['geometric'])} "
            f"({pct(row['ci95'][0])} to {pct(row['ci95'][1])}), median {pct(row['median'])}")


def over_seeds(rows: list[dict], label: str) -> dict:
    """Mean and Student-t 95% half-width over seeds of the pooled, mean and median changes."""
    over = {key: interval([r[key] for r in rows]) for key in ("pooled", "geometric", "median")}
    print(f"{label}: " + ", ".join(f"{key} {pct(v['mean'])} ± {100 * v['half_width']:.1f}%"
                                   for key, v in over.items()))
    return over


if __name__ == "__main__":
    sys.exit(run_script(main))
