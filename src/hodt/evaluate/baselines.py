"""Score every baseline of a scenario on the common evaluation episode(s)."""

from __future__ import annotations

import json
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from hodt.config import Config
from hodt.evaluate.rollout import delay_stats, rollout
from hodt.report.figures import delay_distribution
from hodt.scenarios import Scenario


def run_baselines(
    config: Config, scenario: Scenario, methods: list[str], device, out: Path, console: Console
) -> dict:
    seed, episodes = config.evaluation.seed, config.evaluation.episodes
    results, delays_ms = {}, {}
    progress = Progress(
        TextColumn("{task.description:<14}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )
    with progress:
        for name in methods:
            env = scenario.make_env(config, "evaluation", seed, range(episodes), device)
            policy = scenario.make_policy(name, env, config, seed)
            task = progress.add_task(name, total=env.traffic.slots)
            result = rollout(env, policy, on_slot=lambda slot, t=task: progress.update(t, completed=slot))
            results[name] = delay_stats(result.delays)
            delays_ms[name] = (result.delays.delay_s * 1e3).cpu().numpy()
    slots = config.power.traffic.slots if scenario.name == "power" else config.beam.traffic.slots
    summary = {
        "scenario": scenario.name,
        "seed": seed,
        "episodes": episodes,
        "slots": slots,
        "methods": results,
    }
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "baselines.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(out / "baselines.json")
    kind = "CCDF" if scenario.complementary_delay_plot else "CDF"
    delay_distribution(
        delays_ms,
        out / f"delay_{kind.lower()}.png",
        complementary=scenario.complementary_delay_plot,
        title=f"{scenario.name}: packet delay {kind} (seed {seed}, {episodes} episode(s))",
    )
    return summary


def print_table(summary: dict, console: Console) -> None:
    table = Table(
        title=f"{summary['scenario']}: packet delay (ms), evaluation seed {summary['seed']}, "
        f"{summary['episodes']} episode(s) x {summary['slots']} slots"
    )
    for column in ("method", "mean", "90th pct.", "99th pct.", "delivered", "undelivered"):
        table.add_column(column, justify="left" if column == "method" else "right")
    for name, row in summary["methods"].items():
        table.add_row(
            name,
            f"{row['mean_ms']:.1f}",
            f"{row['p90_ms']:.1f}",
            f"{row['p99_ms']:.1f}",
            str(row["delivered"]),
            str(row["undelivered"]),
        )
    console.print(table)
