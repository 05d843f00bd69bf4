"""Overlay the learning curves of several fine-tuning runs, e.g. an ablation table's.

One figure, two panels sharing the iteration axis. Top: each run's mean delay on the common
evaluation episode per iteration, as a rolling median over ``--window`` iterations; the raw curve
is too jumpy to compare runs by eye (a single greedy episode swings by tens of ms between
neighbouring iterations). Bottom: the validation return relative to the run's first policy
(mean over validation episodes of return / |first policy's return|, or the ratio of the means for
runs that logged no per-episode returns; -1 is the pretrained policy, higher is better), whatever
criterion the run selected with. A dot marks the iteration each run
kept (``summary.json``). A table of kept and last delays is printed; the last line printed is one
JSON object with the same numbers. A run still going, or stopped early, has no summary.json: it
is drawn as far as it got, with its last logged evaluation as its last delay and no kept policy;
``--max-iterations N`` cuts every run at N the same way.

Run:  uv run python research/compare_runs.py --out docs/figures/ablations.png \\
          --run all=runs/ft_medium --run no_anchor=runs/ft_no_anchor [--window 15] [--max-iterations N]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from hodt.errors import run_script
from hodt.figures import plt, save_figure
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


def load_run(folder: Path, max_iterations: int | None = None) -> dict:
    """metrics.jsonl's rows (those played by the policies after at most ``max_iterations`` updates)
    and summary.json, None for a run still going or stopped early."""
    rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines() if line.strip()]
    if max_iterations is not None:
        rows = [row for row in rows if row["policy_iteration"] <= max_iterations]
    summary_path = folder / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else None
    return {"rows": rows, "summary": summary}


def table_row(rows: list[dict], summary: dict | None, cut: bool) -> dict:
    """Kept and last delays from summary.json; for an unfinished or cut run, no kept policy and
    the last logged evaluation as the last policy's."""
    if summary is None or cut:
        return {"kept_iteration": None, "kept_ms": None, "last_iteration": rows[-1]["policy_iteration"],
                "last_ms": rows[-1]["eval_mean_delay_ms"], "wall_s": rows[-1]["wall_seconds"]}
    kept = summary["selected"]["policy_iteration"] if summary.get("model") == "selected" else None
    return {"kept_iteration": kept, "kept_ms": summary["final"]["mean_ms"],
            "last_iteration": summary["iterations"], "last_ms": summary["last"]["mean_ms"],
            "wall_s": summary["wall_seconds"]}


def _ms(value) -> str:
    return "—" if value is None else f"{value:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", action="append", required=True, metavar="NAME=FOLDER",
                        help="a `hodt finetune` run folder, finished or not (repeatable)")
    parser.add_argument("--max-iterations", type=int, default=None,
                        help="compare only the first N iterations of every run")
    parser.add_argument("--out", required=True, type=Path, help="figure path (.png)")
    parser.add_argument("--window", type=int, default=15, help="iterations of the rolling median")
    parser.add_argument("--title", default="fine-tuning runs compared")
    args = parser.parse_args()
    if args.window < 1:
        parser.error("--window must be >= 1")
    runs = {}
    for item in args.run:
        name, sep, folder = item.partition("=")
        if not sep or not (Path(folder) / "metrics.jsonl").is_file():
            parser.error(f"--run {item}: expected NAME=FOLDER of a fine-tuning run (with metrics.jsonl)")
        runs[name] = load_run(Path(folder), args.max_iterations)
        if not runs[name]["rows"]:
            parser.error(f"--run {item}: no iteration logged yet")

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    table = {}
    for name, run in runs.items():
        rows, summary = run["rows"], run["summary"]
        played = [row["policy_iteration"] for row in rows]
        delay = rolling_median([row["eval_mean_delay_ms"] for row in rows], args.window)
        (line,) = top.plot(played, delay, label=name, linewidth=1.5)
        limit = args.max_iterations
        cut = summary is not None and limit is not None and limit < summary["iterations"]
        table[name] = table_row(rows, summary, cut)
        kept = table[name]["kept_iteration"]
        if kept is not None and kept in played:
            top.plot(kept, delay[played.index(kept)], "o", color=line.get_color())
        relative = relative_validation(rows)
        if relative is not None:
            bottom.plot(played, rolling_median(relative, args.window), color=line.get_color(), linewidth=1.5)
    top.set_ylabel(f"eval mean delay (ms), rolling median of {args.window}")
    top.invert_yaxis()  # up is better on both panels
    top.legend(fontsize=8)
    top.set_title(args.title)
    bottom.axhline(-1.0, color="grey", linestyle="--", linewidth=1)
    bottom.set_ylabel("validation return / |pretrained's|")
    bottom.set_xlabel("iteration (policy after this many updates); dot: the kept policy")
    save_figure(fig, args.out)

    print("| run | kept iteration | kept (ms) | last iteration | last (ms) | wall (s) |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, row in table.items():
        print(f"| {name} | {row['kept_iteration']} | {_ms(row['kept_ms'])} | {row['last_iteration']} | "
              f"{_ms(row['last_ms'])} | {row['wall_s']:.0f} |")
    print(json.dumps({"figure": str(args.out), "runs": table}))


if __name__ == "__main__":
    sys.exit(run_script(main))
