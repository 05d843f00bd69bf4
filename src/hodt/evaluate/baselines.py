"""Score every baseline of a scenario on the common evaluation episode(s)."""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from hodt.config import Config
from hodt.evaluate.delays import delay_stats, packet_ms, save_delays
from hodt.evaluate.scoring import episode_batches, joined, play_baseline
from hodt.figures import delay_distribution
from hodt.files import write_json
from hodt.progress import stage_progress
from hodt.scenarios import Scenario


def _optimality(policies: list) -> dict:
    """How often coordinate descent reached the exhaustive optimum (the Exhaustive policy counts,
    summed over the batches of episodes)."""
    slots, optimal = sum(p.slots for p in policies), sum(p.optimal_slots for p in policies)
    contested = sum(p.contested for p in policies)
    return {
        "slots": slots,
        "optimal_slots": optimal,
        "share": optimal / max(slots, 1),
        "contested_slots": contested,
        "contested_share": sum(p.contested_optimal for p in policies) / max(contested, 1),
    }


def run_baselines(config: Config, scenario: Scenario, methods: list[str], device, out: Path,
                  console: Console, progress: Progress | None = None) -> dict:
    seed, episodes = config.evaluation.seed, config.evaluation.episodes
    summary = {"scenario": scenario.name, "seed": seed, "episodes": episodes,
               "slots": getattr(config, scenario.section).traffic.slots, "methods": {}}
    delays_ms = {}
    with stage_progress(console, progress) as progress:
        for name in methods:
            task = progress.add_task(name, total=summary["slots"], status="")
            played, policies = [], []
            for batch in episode_batches(config, scenario, episodes):  # within evaluation.batch_gib
                result, policy = play_baseline(config, scenario, name, seed, batch, device,
                                               lambda slot, t=task: progress.update(t, completed=slot))
                played.append(result)
                policies.append(policy)
            result = joined(played)
            summary["methods"][name] = delay_stats(result.delays)
            delays_ms[name] = packet_ms(result.delays)
            if hasattr(policies[0], "optimal_slots"):
                summary["coordinate_descent_optimality"] = _optimality(policies)
    write_json(summary, out / "baselines.json")
    save_delays(delays_ms, out / "delays.npz")
    kind = "ccdf" if scenario.complementary_delay_plot else "cdf"
    title = f"{scenario.name}: packet delay {kind.upper()} (seed {seed}, {episodes} episode(s))"
    delay_distribution(delays_ms, out / f"delay_{kind}.png",
                       complementary=scenario.complementary_delay_plot, title=title)
    for name, draw in scenario.figures.items():
        draw(config, seed, out / name)
    return summary


# the width a table of the seven columns needs beside its method names; narrower, one line a method
TABLE_WIDTH = 72
STAT_KEYS = ("mean_ms", "p90_ms", "p99_ms", "delivered_mean_ms")


def print_table(summary: dict, console: Console) -> None:
    """Every method's delays: a table, or on a terminal too narrow for one, a line per method."""
    title = (f"{summary['scenario']}: packet delay (ms), evaluation seed {summary['seed']}, "
             f"{summary['episodes']} episode(s) x {summary['slots']} slots")
    console.print("mean and percentiles count every packet (an undelivered one at its age when the "
                  "episode ends); 'delivered only mean' is the paper's statistic", soft_wrap=True)
    names = max(map(len, summary["methods"]), default=6)
    rows = {name: ["-" if row.get(key) is None else f"{row[key]:.1f}" for key in STAT_KEYS]
            for name, row in summary["methods"].items()}
    if console.width < names + TABLE_WIDTH:
        console.print(title, soft_wrap=True)
        for name, (mean, p90, p99, delivered_mean) in rows.items():
            row = summary["methods"][name]
            console.print(f"{name}: mean {mean}, p90 {p90}, p99 {p99}, delivered only mean {delivered_mean}; "
                          f"{row['delivered']} delivered, {row.get('undelivered', '-')} undelivered",
                          soft_wrap=True, markup=False)
    else:
        table = Table(title=title)
        table.add_column("method", justify="left", no_wrap=True, min_width=names)
        for column in ("mean", "p90", "p99", "delivered only mean", "delivered", "undelivered"):
            table.add_column(column, justify="right")
        for name, cells in rows.items():
            row = summary["methods"][name]
            table.add_row(name, *cells, str(row["delivered"]), str(row.get("undelivered", "-")))
        console.print(table)
    optimality = summary.get("coordinate_descent_optimality")
    if optimality:
        console.print("coordinate descent reached the exhaustive optimum in "
                      f"{optimality['optimal_slots']} of "
                      f"{optimality['slots']} slots ({100 * optimality['share']:.1f}%), and in "
                      f"{100 * optimality['contested_share']:.1f}% of the {optimality['contested_slots']} "
                      "slots where at least two APs had traffic")
