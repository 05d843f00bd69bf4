"""study.md of ``hodt study``: every method's mean delay per condition, each DT against its
teacher episode by episode, and the figure."""

from __future__ import annotations

from pathlib import Path

from hodt.figures import condition_curves
from hodt.files import write_text
from hodt.report.claims import LABELS, percent


def _ms(stats: dict) -> str:
    if stats["mean_ms"] is None:
        return "n/a"
    text = f"{stats['mean_ms']:.1f}"
    return f"{text} ({stats['undelivered']} undelivered)" if stats.get("undelivered") else text


def _header(summary: dict) -> list[str]:
    columns = [f"{row['axis']:g}{' (trained)' if row['trained'] else ''}" for row in summary["conditions"]]
    return [f"| {summary['axis']} | " + " | ".join(columns) + " |",
            "|---|" + "---:|" * len(columns)]


def _delays(summary: dict) -> list[str]:
    lines = _header(summary)
    for name in summary["conditions"][0]["methods"]:
        cells = [_ms(row["methods"][name]) for row in summary["conditions"]]
        lines.append(f"| {LABELS.get(name, name)} | " + " | ".join(cells) + " |")
    return lines + [""]


def _versus(summary: dict) -> list[str]:
    lines = _header(summary)
    for name, first in summary["conditions"][0]["versus_teacher"].items():
        cells = []
        for row in summary["conditions"]:
            paired = row["versus_teacher"][name]
            low, high = paired["ci95"] or (None, None)
            cells.append("n/a" if paired["value"] is None
                         else f"{percent(paired['value'])} [{percent(low)}, {percent(high)}]")
        label = f"{LABELS.get(name, name)} vs {LABELS.get(first['reference'], first['reference'])}"
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines + [""]


def _transmits(summary: dict) -> list[str]:
    lines = _header(summary)
    for name in summary["conditions"][0]["methods"]:
        cells = []
        for row in summary["conditions"]:
            fraction = row["methods"][name].get("transmit_fraction")
            cells.append("—" if fraction is None else f"{100 * fraction:.0f}%")
        lines.append(f"| {LABELS.get(name, name)} | " + " | ".join(cells) + " |")
    return lines + [""]


def write_study_report(summary: dict, out: Path) -> None:
    """OUT/study.md and OUT/figures/study.png from a study's summary (``hodt.reproduce.study``)."""
    conditions = summary["conditions"]
    x = [row["axis"] for row in conditions]
    trained = next(row["axis"] for row in conditions if row["trained"])
    series = {LABELS.get(name, name): [row["methods"][name]["mean_ms"] for row in conditions]
              for name in conditions[0]["methods"]}
    condition_curves(x, series, out / "figures" / "study.png", x_label=summary["axis"],
                     log_x=summary["study"] == "scale", trained=trained,
                     title=f"{summary['scenario']}: trained at {trained:g}, no retraining elsewhere")
    test = summary["test"]
    wall = sum(row["wall_seconds"] for row in conditions)
    lines = [
        f"# hodt study {summary['study']}: {summary['scenario']}",
        "",
        f"`{summary['command']}`",
        "",
        f"The four decision transformers of the reproduction in `{summary['reproduction']}` (training "
        f"seed {summary['train_seed']}), trained at {summary['field']} = {summary['trained_value']:g}, "
        f"scored without retraining where {summary['field']} moved, beside the baselines. Every method "
        f"plays the same sealed test episodes of each condition ({test['episodes']} episodes of test "
        f"seed {test['seed']}; none of them chose anything). Scoring took {wall:.0f} s in all.",
        "",
        "## Mean packet delay (ms)",
        "",
        "Pooled over every delivered packet of the test episodes; packets still queued at the end "
        "of an episode are counted as undelivered.",
        "",
        *_delays(summary),
        "![mean delay per condition](figures/study.png)",
        "",
        "## Each DT against its teacher",
        "",
        "Mean over episodes of the relative change of the DT's mean delay against the baseline that "
        "generated its dataset on the same episode, with its 95% bootstrap interval over episodes "
        "(negative: the DT is faster).",
        "",
        *_versus(summary),
        "## Share of queued agent-slots with a transmission",
        "",
        *_transmits(summary),
    ]
    write_text("\n".join(lines), out / "study.md")
