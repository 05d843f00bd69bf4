"""study.md of ``hodt study``: every method's mean delay per condition, each DT against its
teacher episode by episode, and the figure."""

from __future__ import annotations

from pathlib import Path

from hodt.figures import condition_curves
from hodt.files import write_text
from hodt.report.claims import percent
from hodt.scenarios import label


def _ms(stats: dict) -> str:
    if stats["mean_ms"] is None:
        return "n/a"
    text = f"{stats['mean_ms']:.1f}"
    return f"{text} ({stats['undelivered']} undelivered)" if stats.get("undelivered") else text


def _shown(value) -> str:
    """A condition as the report writes it: numbers in short form, names as they are."""
    return value if isinstance(value, str) else f"{value:g}"


def _header(summary: dict) -> list[str]:
    columns = [f"{_shown(row['axis'])}{' (trained)' if row['trained'] else ''}"
               for row in summary["conditions"]]
    return [f"| {summary['axis']} | " + " | ".join(columns) + " |",
            "|---|" + "---:|" * len(columns)]


def _names(summary: dict) -> list[str]:
    """Every method scored at some condition, in order (an adapted DT only at its own)."""
    return list(dict.fromkeys(name for row in summary["conditions"] for name in row["methods"]))


def _label(name: str) -> str:
    if name.startswith("dt_adapted_"):
        return f"DT fine-tuned here ({name.rpartition('_')[2].capitalize()})"
    return label(name)


def _delays(summary: dict) -> list[str]:
    lines = _header(summary)
    for name in _names(summary):
        cells = [_ms(row["methods"][name]) if name in row["methods"] else "—"
                 for row in summary["conditions"]]
        lines.append(f"| {_label(name)} | " + " | ".join(cells) + " |")
    return lines + [""]


def _interval(paired: dict) -> str:
    """The geometric-mean change with its 95% interval (``hodt.report.claims.paired_interval``)."""
    if paired.get("geometric") is None:
        return "n/a"
    low, high = paired["ci95"]
    return f"{percent(paired['geometric'])} [{percent(low)}, {percent(high)}]"


def _adapted(summary: dict) -> list[str]:
    runs = [(row, run) for row in summary["conditions"] for run in row.get("adapted", [])]
    if not runs:
        return []
    lines = ["## Fine-tuned where the network moved", "",
             "A pretrained DT of the reproduction fine-tuned online at the moved condition "
             "(`hodt finetune --from PRETRAINED --set FIELD=VALUE`), against its teacher, against the DT "
             "fine-tuned at the trained condition and against its pretrained start, on the same test "
             "episodes of that condition (geometric-mean change of the per-episode mean delay, "
             "95% bootstrap interval over episodes).", "",
             f"| DT | {summary['axis']} | online episodes | mean delay (ms) | vs its teacher | "
             "vs fine-tuned at the trained condition | vs its pretrained start |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for row, run in runs:
        episodes = "—" if run["online_episodes"] is None else str(run["online_episodes"])
        delay = _ms(row["methods"][run["name"]])
        lines.append(f"| {_label(run['name'])} | {_shown(row['axis'])} | {episodes} | {delay} | "
                     f"{_interval(run['versus_teacher'])} vs {label(run['teacher'])} | "
                     f"{_interval(run['versus_finetuned'])} | {_interval(run['versus_pretrained'])} |")
    return lines + [""]


def _versus(summary: dict) -> list[str]:
    lines = _header(summary)
    for name, first in summary["conditions"][0]["versus_teacher"].items():
        cells = []
        for row in summary["conditions"]:
            cells.append(_interval(row["versus_teacher"][name]))
        compared = f"{label(name)} vs {label(first['reference'])}"
        lines.append(f"| {compared} | " + " | ".join(cells) + " |")
    return lines + [""]


def _transmits(summary: dict) -> list[str]:
    lines = _header(summary)
    for name in _names(summary):
        cells = []
        for row in summary["conditions"]:
            fraction = row["methods"].get(name, {}).get("transmit_fraction")
            cells.append("—" if fraction is None else f"{100 * fraction:.0f}%")
        lines.append(f"| {_label(name)} | " + " | ".join(cells) + " |")
    return lines + [""]


def write_study_report(summary: dict, out: Path) -> None:
    """OUT/study.md and OUT/figures/study.png from a study's summary (``hodt.reproduce.study``)."""
    conditions = summary["conditions"]
    x = [row["axis"] for row in conditions]
    trained = next(row["axis"] for row in conditions if row["trained"])
    series = {_label(name): [row["methods"].get(name, {}).get("mean_ms") for row in conditions]
              for name in _names(summary)}
    condition_curves(x, series, out / "figures" / "study.png", x_label=summary["axis"],
                     log_x=summary["study"] == "scale", trained=trained,
                     title=f"{summary['scenario']}: trained at {_shown(trained)}, no retraining elsewhere"
                     + (" (but 'fine-tuned here')" if any(row.get("adapted") for row in conditions) else ""))
    test = summary["test"]
    wall = sum(row["wall_seconds"] for row in conditions)
    lines = [
        f"# hodt study {summary['study']}: {summary['scenario']}",
        "",
        f"`{summary['command']}`",
        "",
        f"The decision transformers of the reproduction in `{summary['reproduction']}` (training "
        f"seed {summary['train_seed']}), trained at {summary['field']} = {_shown(summary['trained_value'])}, "
        f"scored without retraining where {summary['field']} moved, beside the baselines. Every method "
        f"plays the same sealed test episodes of each condition ({test['episodes']} episodes of test "
        f"seed {test['seed']}; none of them chose anything). Scoring took {wall:.0f} s in all.",
        "",
        "## Mean packet delay (ms)",
        "",
        "Mean over every packet of the test episodes, one still queued when its episode ends counted "
        "at its age then; in brackets, how many were still queued.",
        "",
        *_delays(summary),
        "![mean delay per condition](figures/study.png)",
        "",
        "## Each DT against its teacher",
        "",
        "Geometric-mean change of the DT's mean delay against the baseline that generated its "
        "dataset on the same episode (exp of the mean over episodes of the log-ratio, minus 1), with "
        "its 95% bootstrap interval over episodes (negative: the DT is faster).",
        "",
        *_versus(summary),
        *_adapted(summary),
        "## Share of queued agent-slots with a transmission",
        "",
        *_transmits(summary),
    ]
    write_text("\n".join(lines), out / "study.md")
