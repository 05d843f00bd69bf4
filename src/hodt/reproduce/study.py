"""``hodt study scale|load|channel``: a reproduction's four DTs, scored without retraining where the
network moved (more cells, another packet load, 3GPP channels), beside the baselines, on the sealed
test episodes.

A condition is one value of one field of the scenario's config section (``power.rings`` for
``scale``, ``power.traffic.arrival_rate_pps`` for ``load``, ``power.channel`` for ``channel``);
everything else is the reproduction's
config. Every method plays the same test episodes of each condition (the ``test`` seed purpose,
``reproduce.test_seed``, ``reproduce.test_episodes``). The trained condition is the reproduction's
own test set, read from its test stage when that is done. Each condition is scored once into
``OUT/conditions/<field>=<value>.json`` with the config it was scored under and the SHA-256 of every
DT's model file, so an interrupted study resumes where it stopped, a changed config scores again
(compared as stage keys are: fields at their neutral value left out), and a DT whose model changed
(another reproduction in the same ``--out``) is scored again alone.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console

from hodt import config as configuration
from hodt.config import Config
from hodt.errors import UserError
from hodt.evaluate.ledger import default_ledger, scoring_test
from hodt.files import file_sha256, write_json
from hodt.progress import stage_progress
from hodt.report.claims import paired_interval
from hodt.report.study import write_study_report
from hodt.reproduce.pipeline import chains, dataset_policy, dt_stages, plan, score_methods
from hodt.reproduce.rescore import protocol_config, read_report, shipped_models
from hodt.scenarios import SCENARIOS


@dataclass(frozen=True)
class Study:
    name: str
    field: str  # dotted path inside the scenario's section
    label: str  # what the report's axis shows
    defaults: tuple  # the conditions studied unless the user names others
    cast: type = float
    relative: bool = False  # defaults are multiples of the trained value

    def default_values(self, trained) -> list:
        return [self.cast(round(d * trained, 6)) if self.relative else d for d in self.defaults]

    def parse(self, raw):
        """A condition's value as a config file or ``--set`` wrote it."""
        return self.cast(raw) if self.cast is str else self.cast(float(raw))

    def axis_value(self, value, section) -> float:
        """The value the report's axis shows: the number of cells for ``rings``."""
        return section.num_links if self.field == "rings" else value


STUDIES = {
    "scale": Study("scale", "rings", "cells", (3, 4, 6), int),
    # power, trained at 25 packets/s: 15, 20 and 30
    "load": Study("load", "traffic.arrival_rate_pps", "arrival rate (packets/s)", (0.6, 0.8, 1.2),
                  relative=True),
    "channel": Study("channel", "channel", "large-scale channel", ("uma", "umi"), str),
}



def _current(config: Config, scenario: str, path: str):
    node = getattr(config, SCENARIOS[scenario].section)
    for part in path.split("."):
        node = getattr(node, part)
    return node


def condition_config(config: Config, scenario: str, study: Study, value) -> Config:
    moved = configuration.override(config, f"{SCENARIOS[scenario].section}.{study.field}", str(value))
    configuration.validate(moved)
    return moved


def shipped_report(config: Config, scenario: str, train_seed: int, reproduction: Path) -> dict | None:
    """The results.json of a report that ships its policies (``hodt rescore`` reads the same), when
    ``reproduction`` is one made with this config; None for a ``hodt reproduce --out`` folder."""
    if not (reproduction / "results.json").is_file() or (reproduction / "stages").is_dir():
        return None
    saved = read_report(reproduction)
    same = (saved["scenario"] == scenario and saved["seed"] == train_seed
            and configuration.key_dict(protocol_config(saved)) == configuration.key_dict(config))
    if not same:
        raise UserError(f"--reproduction {reproduction}: its report was made with another config, scenario "
                        "or training seed; give the --preset, --train-seed, --algorithm and --set it ran")
    return saved


def trained_models(config: Config, scenario: str, train_seed: int, reproduction: Path) -> dict[str, Path]:
    """The DTs of the reproduction in ``reproduction`` made with exactly this config: its stages, or
    the policies its report ships."""
    dts = dt_stages(chains(config))
    saved = shipped_report(config, scenario, train_seed, reproduction)
    if saved is not None:
        models = shipped_models(reproduction, saved)
        return {name: models[name] for name in dts}
    stages = plan(config, scenario, train_seed, reproduction)
    missing = [name for name in dts.values() if not stages[name].done]
    if missing:
        raise UserError(
            f"--reproduction {reproduction}: no finished {', '.join(missing)} stage for this config; "
            f"run `hodt reproduce {scenario}` with the same --preset, --train-seed, --algorithm and --set "
            "first")
    return {name: stages[stage].folder / "model.pt" for name, stage in dts.items()}


def _trained_condition_scores(config: Config, scenario: str, seed: int, reproduction: Path) -> dict | None:
    """The reproduction's own test-set scores, restricted to what a study reports."""
    saved = shipped_report(config, scenario, seed, reproduction)
    if saved is not None:
        test, r = saved["test"], config.reproduce
        if (test["seed"], test["episodes"]) != (r.test_seed, r.test_episodes):
            return None  # scored on another protocol's test set: score here again
        # without what the report added to each row (``with_references``)
        added = ("information", "reference", "median_change", "episodes_better", "episodes_compared")
        methods = {name: {k: v for k, v in row.items() if k not in added}
                   for name, row in test["methods"].items()}
    else:
        path = plan(config, scenario, seed, reproduction)["test"].folder / "test.json"
        if not path.is_file():
            return None
        methods = json.loads(path.read_text())["methods"]
    studied = [*SCENARIOS[scenario].studied_baselines, *dt_stages(chains(config))]
    return {name: methods[name] for name in studied}


def _comparisons(config: Config, scenario: str, methods: dict[str, dict]) -> dict[str, dict]:
    """Each DT against the baseline that generated its dataset, episode by episode."""
    out = {}
    for name in dt_stages(chains(config)):
        teacher = dataset_policy(config, SCENARIOS[scenario], name.rpartition("_")[2])
        out[name] = {"reference": teacher,
                     **paired_interval(methods[name]["episodes"], methods[teacher]["episodes"])}
    return out


@dataclass(frozen=True)
class Adapted:
    """A fine-tuning run of one of the reproduction's pretrained DTs where the network moved
    (``hodt finetune --from PRETRAINED --set FIELD=VALUE``), scored at its own condition."""
    name: str  # dt_adapted_<chain>
    quality: str
    value: object  # the studied field's value it was fine-tuned at
    model: Path
    online_episodes: int | None


def adapted_runs(config: Config, scenario: str, train_seed: int, reproduction: Path, study: Study,
                 runs: list[Path]) -> list[Adapted]:
    """Each run's chain (the reproduction's pretrained DT it started from) and condition."""
    models = trained_models(config, scenario, train_seed, reproduction)
    starts = {file_sha256(models[f"dt_pretrained_{q}"]): q for q in chains(config)}
    path = f"{SCENARIOS[scenario].section}.{study.field}"
    found = []
    for run in runs:
        if not all((run / name).is_file() for name in ("model.pt", "config.json", "summary.json")):
            raise UserError(f"--adapted {run}: no finished `hodt finetune` run (model.pt, summary.json)")
        source = json.loads((run / "config.json").read_text()).get("source", {})
        quality = starts.get(source.get("pretrained_model_sha256"))
        if quality is None:
            raise UserError(f"--adapted {run}: not fine-tuned from one of this reproduction's pretrained DTs")
        moved = source.get("moved", {})
        if path not in moved:
            raise UserError(f"--adapted {run}: fine-tuned without moving {path} (`--set {path}=VALUE`)")
        episodes = json.loads((run / "summary.json").read_text()).get("online_episodes", {}).get("total")
        value = study.parse(moved[path])
        found.append(Adapted(f"dt_adapted_{quality}", quality, value, run / "model.pt", episodes))
    names = [a.name for a in found]
    if len(set(names)) < len(names):
        raise UserError("--adapted: at most one run per chain")
    return found


def _adapted_scores(condition: Config, scenario: str, run: Adapted, out: Path, device,
                    console: Console | None, ledger: Path) -> dict:
    """The adapted DT on the condition's test episodes, cached by its model and the config."""
    path = out / "conditions" / f"{run.name}.json"
    key = {"model_sha256": file_sha256(run.model), "config": configuration.to_dict(condition)}
    saved = json.loads(path.read_text()) if path.is_file() else {}
    same_model = saved.get("model_sha256") == key["model_sha256"]
    if same_model and configuration.computed_under(saved.get("config"), condition):
        return saved["scores"]
    scores = _score_condition(condition, scenario, {run.name: run.model}, run.name, device, console,
                              ledger, baselines=())[run.name]
    write_json({**key, "scores": scores}, path)
    return scores


def _adaptation(config: Config, scenario: str, run: Adapted, methods: dict) -> dict:
    """The adapted DT against its teacher, the DT fine-tuned at the trained condition and its
    pretrained start, on the same test episodes of its condition."""
    ours = methods[run.name]["episodes"]
    teacher = dataset_policy(config, SCENARIOS[scenario], run.quality)
    return {"name": run.name, "value": run.value, "online_episodes": run.online_episodes, "teacher": teacher,
            **{f"versus_{what}": paired_interval(ours, methods[reference]["episodes"])
               for what, reference in (("teacher", teacher), ("finetuned", f"dt_finetuned_{run.quality}"),
                                       ("pretrained", f"dt_pretrained_{run.quality}"))}}


def _score_condition(condition: Config, scenario: str, models: dict[str, Path], label: str, device,
                     console: Console | None, ledger: Path, baselines=None) -> dict[str, dict]:
    """The methods on the condition's test episodes, after a line in the test ledger."""
    r = condition.reproduce
    baselines = SCENARIOS[scenario].studied_baselines if baselines is None else baselines
    resolved = json.dumps(configuration.key_dict(condition), sort_keys=True)
    key = hashlib.sha256(resolved.encode()).hexdigest()[:12]
    with scoring_test(ledger, scenario=scenario, key=key, seed=r.test_seed, episodes=r.test_episodes,
                      methods=[*baselines, *models], what=f"hodt study: condition {label}"), \
            stage_progress(console) as progress:
        return score_methods(condition, SCENARIOS[scenario], list(baselines), models,
                             r.test_seed, r.test_episodes, "test", device, progress, label)


def _update_condition(path: Path, value, condition: Config, scenario: str, models: dict[str, Path],
                      digests: dict[str, str], own: dict | None, device, console: Console | None,
                      label: str, ledger: Path) -> None:
    """Score what ``path`` lacks for this condition: everything when its config changed, else the DTs
    whose model file is not the one it was scored with. ``own``: the reproduction's own test-set
    scores (the trained condition), taken instead of scoring when there."""
    resolved = configuration.to_dict(condition)
    saved = json.loads(path.read_text()) if path.is_file() else {}
    if not configuration.computed_under(saved.get("config"), condition):
        saved = {}
    stale = [name for name in models if saved.get("models", {}).get(name) != digests[name]]
    if saved and not stale:
        return
    started = time.perf_counter()
    if own is not None:
        scored = own
    elif saved:
        scored = {**saved["methods"], **_score_condition(condition, scenario, {n: models[n] for n in stale},
                                                         label, device, console, ledger, baselines=())}
    else:
        scored = _score_condition(condition, scenario, models, label, device, console, ledger)
    wall = saved.get("wall_seconds", 0.0) + time.perf_counter() - started
    write_json({"value": value, "config": resolved, "models": digests, "methods": scored,
                "wall_seconds": wall}, path)


def run_study(study_name: str, scenario: str, config: Config, train_seed: int, reproduction: Path,
              values: list, out: Path, device, command: str, console: Console | None = None,
              adapted: list[Path] = (), ledger: Path | None = None) -> dict:
    """Score every condition (cached per condition), then write OUT/study.md and OUT/study.json.
    ``adapted``: fine-tuning runs where the network moved, each scored at its own condition. Every
    scoring of test episodes is first a line in ``ledger`` (default: ``default_ledger(out)``)."""
    ledger = ledger or default_ledger(out)
    study = STUDIES[study_name]
    if study.field not in SCENARIOS[scenario].condition_fields:
        supported = [name for name, s in SCENARIOS.items() if study.field in s.condition_fields]
        raise UserError(f"hodt study {study_name} supports {', '.join(supported)}, not {scenario}")
    models = trained_models(config, scenario, train_seed, reproduction)
    runs = adapted_runs(config, scenario, train_seed, reproduction, study, list(adapted))
    trained = study.cast(_current(config, scenario, study.field))
    values = sorted({trained, *(study.cast(v) for v in values or study.default_values(trained)),
                     *(run.value for run in runs)})
    conditions = [condition_config(config, scenario, study, v) for v in values]  # validated before any work
    section_name = SCENARIOS[scenario].section
    rows = []
    digests = {name: file_sha256(model) for name, model in models.items()}
    for value, condition in zip(values, conditions, strict=True):
        path = out / "conditions" / f"{study.field}={value}.json"
        own = _trained_condition_scores(config, scenario, train_seed, reproduction) if value == trained \
            else None
        _update_condition(path, value, condition, scenario, models, digests, own, device, console,
                          f"{study.field}={value}", ledger)
        saved = json.loads(path.read_text())
        here = [run for run in runs if run.value == value]
        methods = dict(saved["methods"])
        for run in here:
            methods[run.name] = _adapted_scores(condition, scenario, run, out, device, console, ledger)
        rows.append({"value": value, "axis": study.axis_value(value, getattr(condition, section_name)),
                     "trained": value == trained, "wall_seconds": saved["wall_seconds"],
                     "methods": methods,
                     "versus_teacher": _comparisons(config, scenario, saved["methods"]),
                     "adapted": [_adaptation(config, scenario, run, methods) for run in here]})
    r = config.reproduce
    summary = {"command": command, "study": study_name, "scenario": scenario,
               "field": f"{section_name}.{study.field}", "axis": study.label, "trained_value": trained,
               "train_seed": train_seed, "reproduction": str(reproduction),
               "test": {"purpose": "test", "seed": r.test_seed, "episodes": r.test_episodes},
               "conditions": rows}
    write_json(summary, out / "study.json")
    write_study_report(summary, out)
    return summary
