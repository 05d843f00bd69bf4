"""Overlay the learning curves of several fine-tuning runs, e.g. an ablation table's.

One figure, two panels sharing the iteration axis. Top: each run's mean delay on the common
evaluation episode per iteration, as a rolling median over ``--window`` iterations; the raw curve
is too jumpy to compare runs by eye (a single greedy episode swings by tens of ms between
neighbouring iterations). Bottom: the validation return relative to the run's first policy
(mean over validation episodes of return / |first policy's return|, or the ratio of the means for
runs that logged no per-episode returns; -1 is the pretrained policy, higher is better), whatever
criterion the run selected with. A dot marks the iteration each run
kept (``summary.json``). A table of kept and last delays is printed; the last line printed is one
JSON object with the same numbers.

Run:  uv run python diagnostics/compare_runs.py --out docs/figures/ablations.png \\
          --run all=runs/ft_medium --run no_anchor=runs/ft_no_anchor [--window 15]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hodt.report.figures import plt, save_figure
from hodt.train.finetune import validation_score


def rolling_median(values: list[float], window: int) -> np.ndarray:
    """Median of the last ``window`` values at every point (fewer at the start); NaNs ignored."""
    array = np.array([np.nan if v is None else v for v in values], dtype=np.float64)
    return np.array([np.nanmedian(array[max(0, i + 1 - window) : i + 1]) for i in range(array.size)])


def relative_validation(rows: list[dict]) -> list[float] | None:
    """Per iteration: mean over validation episodes of return / |the first policy's return|.

    Runs made before per-episode validation returns were logged get the ratio of the means."""
    if not rows or rows[0].get("validation_return") is None:
        return None  # no validation episodes
    if rows[0].get("validation_returns"):
        reference = rows[0]["validation_returns"]
        return [validation_score(row["validation_returns"], reference, "relative") for row in rows]
    return [row["validation_return"] / abs(rows[0]["validation_return"]) for row in rows]


def load_run(folder: Path) -> dict:
    rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines() if line.strip()]
    summary = json.loads((folder / "summary.json").read_text())
    return {"rows": rows, "summary": summary}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", action="append", required=True, metavar="NAME=FOLDER",
                        help="a finished `hodt finetune` run folder (repeatable)")
    parser.add_argument("--out", required=True, type=Path, help="figure path (.png)")
    parser.add_argument("--window", type=int, default=15, help="iterations of the rolling median")
    parser.add_argument("--title", default="fine-tuning runs compared")
    args = parser.parse_args()
    if args.window < 1:
        parser.error("--window must be >= 1")
    runs = {}
    for item in args.run:
        name, sep, folder = item.partition("=")
        if not sep or not (Path(folder) / "summary.json").is_file():
            parser.error(f"--run {item}: expected NAME=FOLDER of a finished fine-tuning run")
        runs[name] = load_run(Path(folder))

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    table = {}
    for name, run in runs.items():
        rows, summary = run["rows"], run["summary"]
        played = [row["policy_iteration"] for row in rows]
        delay = rolling_median([row["eval_mean_delay_ms"] for row in rows], args.window)
        (line,) = top.plot(played, delay, label=name, linewidth=1.5)
        kept = summary["selected"]["policy_iteration"] if summary.get("model") == "selected" else None
        if kept is not None and kept in played:
            top.plot(kept, delay[played.index(kept)], "o", color=line.get_color())
        relative = relative_validation(rows)
        if relative is not None:
            bottom.plot(played, rolling_median(relative, args.window), color=line.get_color(), linewidth=1.5)
        table[name] = {"kept_iteration": kept, "kept_ms": summary["final"]["mean_ms"],
                       "last_ms": summary["last"]["mean_ms"],
                       "wall_s": summary["wall_seconds"]}
    top.set_ylabel(f"eval mean delay (ms), rolling median of {args.window}")
    top.invert_yaxis()  # up is better on both panels
    top.legend(fontsize=8)
    top.set_title(args.title)
    bottom.axhline(-1.0, color="grey", linestyle="--", linewidth=1)
    bottom.set_ylabel("validation return / |pretrained's|")
    bottom.set_xlabel("iteration (policy after this many updates); dot: the kept policy")
    save_figure(fig, args.out)

    print("| run | kept iteration | kept (ms) | last (ms) | wall (s) |")
    print("|---|---:|---:|---:|---:|")
    for name, row in table.items():
        print(f"| {name} | {row['kept_iteration']} | {row['kept_ms']:.1f} | {row['last_ms']:.1f} | "
              f"{row['wall_s']:.0f} |")
    print(json.dumps({"figure": str(args.out), "runs": table}))


if __name__ == "__main__":
    main()
