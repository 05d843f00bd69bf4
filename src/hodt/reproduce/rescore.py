"""``hodt rescore REPORT``: a reproduction's report scored again from the policies it ships.

A report written by ``hodt reproduce`` ships every DT it scored (``REPORT/policies/<name>/``) and
the resolved config it ran with (``results.json``). Rescoring plays those policies and every
baseline again, without training, on the episodes of the current protocol (the common episode,
the development episodes and the sealed test set, the last after a line in the test ledger), judges
every claim as the report does, and compares each number with the report's own: on the CPU kernels
the report was made on, every number agrees bit for bit; on others the comparison says how close.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from rich.console import Console

from hodt import config as configuration
from hodt.checkpoint import cpu_capability
from hodt.config import PRESETS, Config
from hodt.errors import UserError
from hodt.evaluate.ledger import scoring_test
from hodt.files import file_sha256, write_json, write_text
from hodt.progress import stage_progress
from hodt.report.claims import check_claims, check_claims_paired, percent
from hodt.reproduce.pipeline import ROW_KEYS, information, protocol_record, score_methods, with_references
from hodt.scenarios import SCENARIOS, label, load_config

# the protocol's fields: taken from the current defaults, whatever the report ran with
PROTOCOL_FIELDS = ("evaluation.seed", "evaluation.episodes", "reproduce.held_out_seed",
                   "reproduce.held_out_episodes", "reproduce.test_seed", "reproduce.test_episodes")


def read_report(report: Path) -> dict:
    path = Path(report) / "results.json"
    if not path.is_file():
        raise UserError(f"{report}: no results.json there; give a `hodt reproduce --out` folder or a report "
                        "folder under docs/results")
    try:
        saved = json.loads(path.read_text())
    except ValueError:
        raise UserError(f"{path} is not readable JSON; the report folder is damaged") from None
    if "seed_list" in saved:
        raise UserError(f"{report} holds a sweep's summary; give one of its seeds' folders "
                        f"({Path(report) / 'seed_0'}, ...)")
    if "policies" not in saved or "config" not in saved:
        raise UserError(f"{report}: the report ships no policies (results.json has no 'policies'); "
                        "regenerate it with `hodt reproduce`")
    return saved


def protocol_config(saved: dict) -> Config:
    """The report's config with the current protocol's episodes (``PROTOCOL_FIELDS``) of its preset;
    a report of a config built in Python (no named preset) keeps its own."""
    config = configuration.from_dict(Config, saved["config"])
    if saved.get("preset") not in PRESETS:
        return config
    current = load_config(saved["preset"], {}, saved["scenario"], saved.get("algorithm", "hodt"))
    for path in PROTOCOL_FIELDS:
        section, name = path.split(".")
        config = configuration.override(config, path, getattr(getattr(current, section), name))
    configuration.validate(config)
    return config


def shipped_models(report: Path, saved: dict) -> dict[str, Path]:
    """Each shipped DT's model.pt, checked against the digest the report recorded."""
    models = {}
    for name, entry in saved["policies"].items():
        model = Path(report) / entry["folder"] / "model.pt"
        if not model.is_file():
            raise UserError(f"{report}: {entry['folder']}/model.pt is missing; the report folder is "
                            "incomplete")
        if file_sha256(model) != entry["model_sha256"]:
            raise UserError(f"{model} is not the policy the report scored (its SHA-256 differs)")
        models[name] = model
    return models


def _score(config: Config, scenario, models: dict[str, Path], seed: int, episodes: int, purpose: str,
           device, console: Console, label: str) -> dict:
    with stage_progress(console) as progress:
        methods = score_methods(config, scenario, list(scenario.methods), models, seed, episodes, purpose,
                                device, progress, label)
    slots = getattr(config, scenario.section).traffic.slots
    return {"purpose": purpose, "seed": seed, "episodes": episodes, "slots": slots, "methods": methods}


def rescore(report: Path, out: Path, device, ledger: Path, command: str,
            console: Console | None = None) -> dict:
    """Score the report's shipped policies and the baselines on the current protocol's episodes;
    write ``OUT/rescored.json`` and ``OUT/rescored.md``."""
    console = console or Console(stderr=True)
    saved = read_report(report)
    scenario_name = saved["scenario"]
    scenario = SCENARIOS[scenario_name]
    config = protocol_config(saved)
    models = shipped_models(report, saved)
    e, r = config.evaluation, config.reproduce
    common = _score(config, scenario, models, e.seed, e.episodes, "evaluation", device, console, "common")
    held_out = _score(config, scenario, models, r.held_out_seed, r.held_out_episodes, "evaluation", device,
                      console, "held-out")
    digests = "".join(entry["model_sha256"] for entry in saved["policies"].values())
    with scoring_test(ledger, scenario=scenario_name, key=hashlib.sha256(digests.encode()).hexdigest()[:12],
                      seed=r.test_seed, episodes=r.test_episodes, methods=[*scenario.methods, *models],
                      what=f"hodt rescore {report}", command=command) as line:
        test = _score(config, scenario, models, r.test_seed, r.test_episodes, "test", device, console, "test")
    test["ledger"] = line
    results = {
        "report": str(report), "scenario": scenario_name, "algorithm": saved.get("algorithm"),
        "preset": saved.get("preset"), "seed": saved.get("seed"), "command": command,
        "cpu_capability": cpu_capability(), "report_cpu_capability": saved.get("cpu_capability"),
        "protocol": protocol_record(config),
        "methods": {name: {**{k: row.get(k) for k in ROW_KEYS}, "information": information(scenario, name)}
                    for name, row in common["methods"].items()},
        "claims": check_claims(scenario_name, common["methods"]),
        "held_out": with_references(held_out, config, scenario_name),
        "test": with_references(test, config, scenario_name),
    }
    for claim, on_test in zip(results["claims"], check_claims_paired(scenario_name, test["methods"]),
                              strict=True):
        claim["test"] = on_test
    results["agreement"] = agreement(saved, results)
    write_json(results, Path(out) / "rescored.json")
    write_text(rescored_markdown(results), Path(out) / "rescored.md")
    return results


def _sets(results: dict) -> dict[str, tuple[dict | None, dict]]:
    """Each set of episodes -> (its protocol, method -> row)."""
    common = results.get("protocol", {}).get("development", {}).get("common")
    out = {"common": (common, results.get("methods", {}))}
    for name in ("held_out", "test"):
        if name in results:
            out[name] = ({k: results[name].get(k) for k in ("purpose", "seed", "episodes", "slots")},
                         results[name]["methods"])
    return out


def agreement(saved: dict, rescored: dict) -> dict:
    """Per set of episodes the report and the rescoring share: how many methods' numbers are equal
    bit for bit, and the largest relative difference of a mean delay (or of one episode's)."""
    out = {}
    theirs, ours = _sets(saved), _sets(rescored)
    for name, (protocol, methods) in ours.items():
        if name not in theirs or theirs[name][0] != protocol:
            out[name] = {"compared": 0, "note": "the report scored other episodes here"}
            continue
        before = theirs[name][1]
        shared = [m for m in methods if m in before and before[m].get("mean_ms") is not None]
        equal, largest = 0, 0.0
        for method in shared:
            keys = ["mean_ms", "episodes"] if name != "common" else ["mean_ms"]
            values_then = [before[method].get(k) for k in keys]
            values_now = [methods[method].get(k) for k in keys]
            equal += values_then == values_now
            for then, now in zip(_flat(values_then), _flat(values_now), strict=False):
                if then and now is not None:
                    largest = max(largest, abs(now / then - 1))
        out[name] = {"compared": len(shared), "bit_identical": equal, "largest_relative_difference": largest}
    return out


def _flat(values) -> list:
    flat = []
    for value in values:
        flat.extend(value if isinstance(value, list) else [value])
    return flat


def rescored_markdown(results: dict) -> str:
    lines = [f"# hodt rescore: {results['report']}", "",
             f"Produced by `{results['command']}` on {results['cpu_capability']} CPU kernels (the report: "
             f"{results['report_cpu_capability']}). Every number counts every packet (an undelivered one at "
             "its age when the episode ends).", "",
             "| episodes | methods compared | bit-identical | largest relative difference |",
             "|---|---:|---:|---:|"]
    for name, row in results["agreement"].items():
        if row["compared"]:
            lines.append(f"| {name} | {row['compared']} | {row['bit_identical']} | "
                         f"{100 * row['largest_relative_difference']:.3g}% |")
        else:
            lines.append(f"| {name} | 0 | — | {row['note']} |")
    test = results["test"]
    lines += ["", f"## Sealed test set: {test['episodes']} episodes (seed {test['seed']})", "",
              "| method | information | mean (ms) | delivered-only mean (ms) | undelivered |",
              "|---|---|---:|---:|---:|"]
    for name, row in test["methods"].items():
        mean = "—" if row["mean_ms"] is None else f"{row['mean_ms']:.1f}"
        delivered = "—" if row.get("delivered_mean_ms") is None else f"{row['delivered_mean_ms']:.1f}"
        lines.append(f"| {label(name)} | {row['information']} | {mean} | {delivered} | "
                     f"{row['undelivered']} |")
    lines += ["", "| claim | primary | geometric-mean change | 95% interval | holds |",
              "|---|:---:|---:|---:|:---:|"]
    for claim in results["claims"]:
        t = claim["test"]
        interval = "—" if not t.get("ci95") else f"{percent(t['ci95'][0])} to {percent(t['ci95'][1])}"
        primary = "yes" if t.get("primary") else ""
        lines.append(f"| {claim['text']} | {primary} | {percent(t.get('geometric'))} | {interval} | "
                     f"{'yes' if t['holds'] else 'no'} |")
    return "\n".join(lines) + "\n"
