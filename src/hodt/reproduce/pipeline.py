"""``hodt reproduce``: the paper's three-phase workflow for one scenario, cached stage by stage.

Stages: score the baselines; collect the expert and medium datasets; pretrain on each; fine-tune
each; score the four DT variants on the common evaluation episode; write the report.

Each stage runs in ``OUT/stages/<name>-<key>/`` where ``key`` hashes exactly the inputs that
stage depends on (its config sections and the keys of the stages it reads), so a rerun with the
same config skips finished stages, a changed field reruns only the stages downstream of it, and
stages of different configs never overwrite each other. A stage is finished when its
``stage.json`` exists; an unfinished pretraining or fine-tuning run resumes from its checkpoint.
``--seed`` seeds the training side (datasets, initialization, batches, exploration); the
evaluation episode is the same for every seed, as the comparison requires.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.progress import Progress

from hodt import config as configuration
from hodt.config import Config
from hodt.data.dataset import collect, save
from hodt.errors import UserError
from hodt.evaluate.baselines import run_baselines
from hodt.evaluate.held_out import compare, play_run, score_baseline, score_run
from hodt.evaluate.rollout import delay_stats, load_delays, save_delays
from hodt.files import write_json
from hodt.progress import new_progress, stage_progress
from hodt.report.claims import DT_METHODS, check_claims
from hodt.scenarios import SCENARIOS
from hodt.train.finetune import finetune
from hodt.train.pretrain import pretrain

QUALITIES = ("expert", "medium")
# the report's name of each DT variant -> the stage whose model.pt it is
DT_STAGES = {
    f"dt_{label}_{quality}": f"{step}-{quality}"
    for quality in QUALITIES
    for step, label in (("pretrain", "pretrained"), ("finetune", "finetuned"))
}


def _key(inputs: dict) -> str:
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:12]


def seeded(config: Config, seed: int) -> Config:
    """The config with every training-side seed set to ``seed``."""
    return dataclasses.replace(
        config,
        pretrain=dataclasses.replace(config.pretrain, seed=seed),
        finetune=dataclasses.replace(config.finetune, seed=seed),
    )


@dataclass
class Stage:
    name: str
    inputs: dict
    folder: Path = field(init=False)

    def place(self, root: Path) -> Stage:
        self.key = _key({"stage": self.name, **self.inputs})
        self.folder = root / "stages" / f"{self.name}-{self.key}"
        return self

    @property
    def done(self) -> bool:
        return (self.folder / "stage.json").is_file()

    def finish(self, wall_seconds: float, resumed: bool = False) -> None:
        """Record the stage as done. A resumed training stage is timed by the run's own clock, which
        sums every invocation up to the checkpoint it resumed from; this invocation's time alone
        would hide the earlier ones."""
        metrics = self.folder / "metrics.jsonl"
        if resumed and metrics.is_file():
            wall_seconds = json.loads(metrics.read_text().splitlines()[-1])["wall_seconds"]
        write_json(
            {
                "stage": self.name,
                "key": self.key,
                "inputs": self.inputs,
                "wall_seconds": wall_seconds,
                "resumed": resumed,
            },
            self.folder / "stage.json",
        )

    def record(self) -> dict:
        return json.loads((self.folder / "stage.json").read_text())


def plan(config: Config, scenario_name: str, seed: int, root: Path) -> dict[str, Stage]:
    """Every stage with the inputs it depends on."""
    scenario = SCENARIOS[scenario_name]
    section = configuration.to_dict(getattr(config, scenario.section))
    evaluation = configuration.to_dict(config.evaluation)
    baselines_cfg = configuration.to_dict(config.baselines)
    r = config.reproduce
    stages = {
        "baselines": Stage(
            "baselines",
            {
                "scenario": scenario_name,
                "section": section,
                "baselines": baselines_cfg,
                "evaluation": evaluation,
            },
        )
    }
    for quality in QUALITIES:
        policy = getattr(r, f"{scenario_name}_{quality}")
        if policy not in scenario.methods:
            raise UserError(
                f"config reproduce.{scenario_name}_{quality}={policy!r} must be one of "
                f"{', '.join(scenario.methods)}"
            )
        collect_stage = Stage(
            f"collect-{quality}",
            {
                "scenario": scenario_name,
                "section": section,
                "baselines": baselines_cfg,
                "policy": policy,
                "episodes": getattr(r, f"{scenario_name}_episodes"),
                "seed": seed,
            },
        ).place(root)
        pretrain_stage = Stage(
            f"pretrain-{quality}",
            {
                "dataset": collect_stage.key,
                "model": configuration.to_dict(config.model),
                "pretrain": configuration.to_dict(config.pretrain),
                "evaluation": evaluation,
            },
        ).place(root)
        finetune_stage = Stage(
            f"finetune-{quality}",
            {
                "pretrained": pretrain_stage.key,
                "finetune": configuration.to_dict(config.finetune),
                "evaluation": evaluation,
            },
        ).place(root)
        stages.update(
            {
                collect_stage.name: collect_stage,
                pretrain_stage.name: pretrain_stage,
                finetune_stage.name: finetune_stage,
            }
        )
    stages["baselines"].place(root)
    stages["held-out"] = Stage(
        "held-out",
        {
            "scenario": scenario_name,
            "section": section,
            "baselines": baselines_cfg,
            "seed": r.held_out_seed,
            "episodes": r.held_out_episodes,
            "runs": {name: stages[name].key for name in DT_STAGES.values()},
        },
    ).place(root)
    return stages


def evaluate_run(run_dir: Path, config: Config, device) -> tuple[dict, list]:
    """A trained DT on the common evaluation episode: delay statistics, per-packet delays (ms)."""
    evaluation = config.evaluation
    delays = play_run(run_dir / "model.pt", config, evaluation.seed, evaluation.episodes, device)
    return delay_stats(delays), (delays.delay_s.double() * 1e3).cpu().numpy()


def reproduce(
    scenario_name: str,
    config: Config,
    seed: int,
    out: Path,
    device,
    preset: str = "custom",
    console: Console | None = None,
    show_progress: bool = True,
    only: str | None = None,
) -> dict:
    """Run (or resume) every stage and write OUT/report.md and OUT/results.json.

    ``only="expert"`` (or ``"medium"``) runs just that dataset's collect, pretrain and fine-tune
    stages and writes no report: two such processes fill one OUT in parallel (they touch disjoint
    stage folders), and a final call without ``only`` finds them cached and writes the report.
    """
    if scenario_name not in SCENARIOS:
        raise UserError(f"unknown scenario {scenario_name!r}; expected one of {', '.join(SCENARIOS)}")
    if only is not None and only not in QUALITIES:
        raise UserError(f"--only must be one of {', '.join(QUALITIES)}, got {only!r}")
    held_out = config.reproduce.held_out_episodes > 0 and only is None
    if held_out and config.reproduce.held_out_seed == config.evaluation.seed:
        raise UserError(
            f"config reproduce.held_out_seed={config.reproduce.held_out_seed} equals evaluation.seed: "
            "the held-out episodes would replay the common evaluation episode"
        )
    console = console or Console(stderr=True)
    config = seeded(config, seed)
    scenario = SCENARIOS[scenario_name]
    out = Path(out)
    stages = plan(config, scenario_name, seed, out)
    qualities = QUALITIES if only is None else (only,)
    order = ([] if only else ["baselines"]) + [
        f"{step}-{q}" for step in ("collect", "pretrain", "finetune") for q in qualities
    ] + (["held-out"] if held_out else [])
    wall: dict[str, float] = {}
    cached: list[str] = []
    resumed_stages: list[str] = []
    progress = new_progress(console) if show_progress else None
    context = progress if progress is not None else _Quiet()
    with context:
        total = len(order) + (0 if only else 1)  # the evaluation is a step of its own
        overall = progress.add_task("reproduce", total=total, status=scenario_name) if progress else None
        for name in order:
            stage = stages[name]
            if progress:
                progress.update(overall, status=name)
            if stage.done:
                cached.append(name)
            else:
                resumed = (stage.folder / "checkpoint.pt").is_file()
                started = time.perf_counter()
                _run_stage(stage, stages, config, scenario, seed, device, console, progress)
                stage.finish(time.perf_counter() - started, resumed=resumed)
            record = stage.record()
            wall[name] = record["wall_seconds"]
            if record.get("resumed"):  # stage.json files written before the flag existed lack it
                resumed_stages.append(name)
            if progress:
                progress.advance(overall)
        if only is not None:
            return {"scenario": scenario_name, "only": only, "wall_seconds": wall, "cached_stages": cached,
                    "resumed_stages": resumed_stages}
        if progress:
            progress.update(overall, status="evaluate")
        started = time.perf_counter()
        methods = json.loads((stages["baselines"].folder / "baselines.json").read_text())["methods"]
        delays = load_delays(stages["baselines"].folder / "delays.npz")
        for name, stage_name in DT_STAGES.items():
            folder = stages[stage_name].folder
            if not (folder / "evaluation_delays.npz").is_file():
                stats, ms = evaluate_run(folder, config, device)
                write_json(stats, folder / "evaluation_stats.json")
                save_delays({name: ms}, folder / "evaluation_delays.npz")
            methods[name] = json.loads((folder / "evaluation_stats.json").read_text())
            delays[name] = load_delays(folder / "evaluation_delays.npz")[name]
        wall["evaluate"] = time.perf_counter() - started
        if progress:
            progress.advance(overall)

    from hodt.report.markdown import write_report

    results = {
        "scenario": scenario_name,
        "preset": preset,
        "seed": seed,
        "methods": {name: _four(methods[name]) for name in list(scenario.methods) + list(DT_METHODS)},
        "claims": check_claims(scenario_name, methods),
        "finetuned_policies": {q: kept_policy(stages[f"finetune-{q}"].folder) for q in QUALITIES},
        "wall_seconds": wall,
        "cached_stages": cached,
        "resumed_stages": resumed_stages,
    }
    if held_out:
        results["held_out"] = held_out_results(stages["held-out"].folder, config, scenario_name)
        again = check_claims(scenario_name, results["held_out"]["methods"])
        for claim, on_held_out in zip(results["claims"], again, strict=True):
            claim["held_out"], claim["held_out_holds"] = on_held_out["ours"], on_held_out["holds"]
    write_report(results, config, stages, delays, out)
    return results


def reference_method(name: str, config: Config, scenario_name: str) -> str | None:
    """What a method is compared with episode by episode: a fine-tuned DT with its pretrained
    start, a pretrained DT with the baseline that generated its dataset; a baseline with nothing."""
    for quality in QUALITIES:
        if name == f"dt_finetuned_{quality}":
            return f"dt_pretrained_{quality}"
        if name == f"dt_pretrained_{quality}":
            return getattr(config.reproduce, f"{scenario_name}_{quality}")
    return None


def held_out_results(folder: Path, config: Config, scenario_name: str) -> dict:
    """The held-out stage's scores, each method with its episode-by-episode comparison."""
    saved = json.loads((folder / "held_out.json").read_text())
    for name, row in saved["methods"].items():
        reference = reference_method(name, config, scenario_name)
        row["reference"] = reference
        if reference is not None:
            row.update(compare(row, saved["methods"][reference]))
    return saved


def kept_policy(run_dir: Path) -> dict:
    """Which policy of a fine-tuning run its model.pt holds, and how the last one scored."""
    summary = json.loads((Path(run_dir) / "summary.json").read_text())
    selected = summary.get("selected")
    kept_selected = summary.get("model") == "selected" and selected is not None
    return {
        "model": "selected" if kept_selected else "last",
        "policy_iteration": selected["policy_iteration"] if kept_selected else summary["iterations"],
        "iterations": summary["iterations"],
        "last_mean_ms": summary.get("last", summary["final"])["mean_ms"],
    }


def _four(stats: dict) -> dict:
    return {key: stats.get(key) for key in ("mean_ms", "p90_ms", "p99_ms", "delivered")}


class _Quiet:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _run_stage(
    stage: Stage,
    stages: dict[str, Stage],
    config: Config,
    scenario,
    seed: int,
    device,
    console: Console,
    progress: Progress | None,
) -> None:
    kind, _, quality = stage.name.partition("-")
    folder = stage.folder
    if stage.name == "held-out":
        _score_held_out(stage, stages, config, scenario, device, console, progress)
    elif kind == "baselines":
        run_baselines(config, scenario, list(scenario.methods), device, folder, console, progress=progress)
    elif kind == "collect":
        policy = stage.inputs["policy"]
        episodes = stage.inputs["episodes"]
        folder.mkdir(parents=True, exist_ok=True)
        task = (
            progress.add_task(
                f"collect {quality}", total=getattr(config, scenario.section).traffic.slots, status=policy
            )
            if progress
            else None
        )
        dataset = collect(
            config,
            scenario,
            policy,
            episodes,
            seed,
            device,
            on_slot=(lambda slot: progress.update(task, completed=slot)) if progress else None,
        )
        save(dataset, folder / "dataset.h5")
        if progress:
            progress.remove_task(task)
    elif kind == "pretrain":
        dataset = stages[f"collect-{quality}"].folder / "dataset.h5"
        resume = (folder / "checkpoint.pt").is_file()
        if folder.exists() and not resume:
            shutil.rmtree(folder)  # an interrupted start with nothing to resume from
        pretrain(config, dataset, folder, device, resume=resume, console=console, progress=progress)
    elif kind == "finetune":
        resume = (folder / "checkpoint.pt").is_file()
        if folder.exists() and not resume:
            shutil.rmtree(folder)
        finetune(
            config,
            folder,
            device,
            pretrained=stages[f"pretrain-{quality}"].folder,
            dataset_path=stages[f"collect-{quality}"].folder / "dataset.h5",
            resume=resume,
            console=console,
            progress=progress,
        )
    else:  # a plan/stage-name mismatch is a bug, not a user error
        raise AssertionError(stage.name)


def _score_held_out(stage: Stage, stages: dict[str, Stage], config: Config, scenario, device,
                    console: Console, progress: Progress | None) -> None:
    seed, episodes = stage.inputs["seed"], stage.inputs["episodes"]
    slots = getattr(config, scenario.section).traffic.slots
    scored: dict[str, dict] = {}
    with stage_progress(console, progress) as progress:
        for name in [*scenario.methods, *DT_STAGES]:
            task = progress.add_task(f"held-out {name}", total=slots, status=f"{episodes} episodes")

            def on_slot(slot, task=task):
                progress.update(task, completed=slot)

            if name in DT_STAGES:
                model_path = stages[DT_STAGES[name]].folder / "model.pt"
                scored[name] = score_run(model_path, config, seed, episodes, device, on_slot)
            else:
                scored[name] = score_baseline(config, scenario, name, seed, episodes, device, on_slot)
            progress.remove_task(task)
    summary = {"seed": seed, "episodes": episodes, "slots": slots, "methods": scored}
    write_json(summary, stage.folder / "held_out.json")
