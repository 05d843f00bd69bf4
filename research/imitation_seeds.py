"""Pretrained DTs of several training seeds against their teacher on the sealed test set.

For each seed (the last line ``research/action_head.py`` printed for it, ``--runs``): the DT's pooled
mean delay against the teacher's (both over every delivered packet of the 16 test episodes), the
paired mean change per episode with its 95% bootstrap interval, and the median change per episode.
Then the mean of each over seeds with a Student-t 95% half-width (``hodt.reproduce.sweep.interval``).
The teacher's episodes come from a results.json scored under the same baselines config as the
datasets (``--teacher-results``, e.g. the reproduction made with that config).

Run:  uv run python research/imitation_seeds.py --teacher-results OUT/results.json --runs A.jsonl B.jsonl
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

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
    args = parser.parse_args()
    test = json.loads(args.teacher_results.read_text())["test"]["methods"]
    rows = []
    for path in args.runs:
        run = last_line(path)
        rows.append(seed_row(run, test[run["teacher"]]))
        r = rows[-1]
        print(f"{path.name}: {r['kept']}, {r['ms']:.1f} ms against {r['teacher_ms']:.1f}; "
              f"pooled {pct(r['pooled'])}, "
              f"per episode mean {pct(r['value'])} ({pct(r['ci95'][0])} to {pct(r['ci95'][1])}), "
              f"median {pct(r['median'])}")
    over = {key: interval([r[key] for r in rows]) for key in ("pooled", "value", "median")}
    print("over seeds: " + ", ".join(f"{key} {pct(v['mean'])} ± {100 * v['half_width']:.1f}%"
                                     for key, v in over.items()))
    print(json.dumps({"seeds": rows, "over_seeds": over}))


if __name__ == "__main__":
    main()
