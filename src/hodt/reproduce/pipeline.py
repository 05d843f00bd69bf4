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

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.progress import Progress

from hodt import config as configuration
from hodt.checkpoint import cpu_capability
from hodt.config import Config
from hodt.data.dataset import collect, save
from hodt.errors import UserError
from hodt.evaluate.baselines import run_baselines
from hodt.evaluate.delays import delay_stats, load_delays, packet_ms, save_delays
from hodt.evaluate.ledger import current_command, default_ledger, scoring_test
from hodt.evaluate.scoring import compare, play_run, score_baseline, score_run
from hodt.files import atomic_path, file_sha256, write_json
from hodt.progress import new_progress, stage_progress
from hodt.report.claims import check_claims, check_claims_paired
from hodt.report.markdown import write_report
from hodt.reproduce.chains import run_in_parallel
from hodt.scenarios import DT_INFORMATION, SCENARIOS
from hodt.scenarios import get as get_scenario
from hodt.train.finetune import finetune
from hodt.train.pretrain import pretrain

QUALITIES = ("expert", "medium")


def dt_stages(qualities=QUALITIES) -> dict[str, str]:
    """The report's name of each DT variant of these chains -> the stage whose model.pt it is."""
    steps = (("pretrain", "pretrained"), ("finetune", "finetuned"))
    return {f"dt_{label}_{quality}": f"{step}-{quality}" for quality in qualities for step, label in steps}


DT_STAGES = dt_stages()


def chains(config: Config) -> tuple[str, ...]:
    """The chains a reproduction with ``config`` has (``reproduce.chains``)."""
    return tuple(config.reproduce.chains.split(","))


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


def dataset_policy(config: Config, scenario, quality: str) -> str:
    """The behavior policy of the ``quality`` dataset: the config's, else the scenario's."""
    return getattr(config.reproduce, f"{quality}_policy") or scenario.datasets[quality]


def plan(config: Config, scenario_name: str, seed: int, root: Path) -> dict[str, Stage]:
    """Every stage with the inputs it depends on."""
    scenario = SCENARIOS[scenario_name]
    section = configuration.key_dict(getattr(config, scenario.section))
    evaluation = configuration.key_dict(config.evaluation)
    baselines_cfg = configuration.key_dict(config.baselines)
    r = config.reproduce
    stages = {
        "baselines": Stage(
            "baselines",
            {
                "scenario": scenario_name,
                "section": section,
                "baselines": baselines_cfg,
                "evaluation": evaluation,
                "methods": list(scenario.methods),
            },
        )
    }
    for quality in chains(config):
        policy = scenario.check_method(dataset_policy(config, scenario, quality),
                                       f"config reproduce.{quality}_policy")
        collect_stage = Stage(
            f"collect-{quality}",
            {
                "scenario": scenario_name,
                "section": section,
                "baselines": baselines_cfg,
                "policy": policy,
                "episodes": r.dataset_episodes or scenario.dataset_episodes["paper"],
                "seed": seed,
                **({"action_noise": r.dataset_action_noise} if r.dataset_action_noise else {}),
                **({"polish_sweeps": r.dataset_polish_sweeps} if r.dataset_polish_sweeps else {}),
            },
        ).place(root)
        pretrain_stage = Stage(
            f"pretrain-{quality}",
            {
                "dataset": collect_stage.key,
                "model": configuration.key_dict(config.model),
                "pretrain": configuration.key_dict(config.pretrain),
                "evaluation": evaluation,
            },
        ).place(root)
        finetune_stage = Stage(
            f"finetune-{quality}",
            {
                "pretrained": pretrain_stage.key,
                "finetune": configuration.key_dict(config.finetune),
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
            "methods": list(scenario.methods),
            "runs": {name: stages[name].key for name in dt_stages(chains(config)).values()},
        },
    ).place(root)
    # the sealed test episodes: their own seed purpose, scored once every policy is final
    stages["test"] = Stage(
        "test",
        {
            "scenario": scenario_name,
            "section": section,
            "baselines": baselines_cfg,
            "purpose": "test",
            "seed": r.test_seed,
            "episodes": r.test_episodes,
            "methods": list(scenario.methods),
            "runs": {name: stages[name].key for name in dt_stages(chains(config)).values()},
        },
    ).place(root)
    return stages


# stages another reproduction may lend: what they compute depends on their key's inputs alone; the
# scorings of held-out and test episodes are never lent (a test scoring is this reproduction's own)
REUSABLE = ("baselines", "collect-", "pretrain-", "finetune-")


def reuse_stages(stages: dict[str, Stage], other: Path) -> list[str]:
    """Link into this reproduction the finished stages of ``other`` (another reproduction's OUT)
    whose keys equal this one's unfinished ones: the same inputs, so the same outputs. Hard links
    where the file system allows, copies elsewhere; returns the names reused."""
    reused = []
    for name, stage in stages.items():
        source = Path(other) / "stages" / stage.folder.name
        if stage.done or not name.startswith(REUSABLE) or not (source / "stage.json").is_file():
            continue
        if stage.folder.exists():  # an unfinished run of it here: the finished one replaces it
            shutil.rmtree(stage.folder)
        stage.folder.parent.mkdir(parents=True, exist_ok=True)
        try:
            shutil.copytree(source, stage.folder, copy_function=_link_or_copy)
        except OSError as error:
            raise UserError(f"cannot reuse {source}: {error.strerror or error}") from None
        reused.append(name)
    return reused


def _link_or_copy(source: str, target: str) -> None:
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def evaluate_run(run_dir: Path, config: Config, device) -> tuple[dict, list]:
    """A trained DT on the common evaluation episode: delay statistics, per-packet delays (ms)."""
    evaluation = config.evaluation
    delays = play_run(run_dir / "model.pt", config, evaluation.seed, evaluation.episodes, device).delays
    return delay_stats(delays), packet_ms(delays)


def _check_request(scenario_name: str, config: Config, only: str | None) -> None:
    get_scenario(scenario_name)
    if only is not None and only not in chains(config):
        raise UserError(f"--only must be one of {', '.join(chains(config))} (reproduce.chains), got {only!r}")
    held_out = config.reproduce.held_out_episodes > 0 and only is None
    if held_out and config.reproduce.held_out_seed == config.evaluation.seed:
        raise UserError(
            f"config reproduce.held_out_seed={config.reproduce.held_out_seed} equals evaluation.seed: "
            "the held-out episodes would replay the common evaluation episode"
        )


def _stage_order(qualities: tuple[str, ...], only: str | None, held_out: bool, test: bool) -> list[str]:
    qualities = qualities if only is None else (only,)
    chains = [f"{step}-{q}" for step in ("collect", "pretrain", "finetune") for q in qualities]
    scored = (["held-out"] if held_out else []) + (["test"] if test else [])
    return ([] if only else ["baselines"]) + chains + scored


@dataclass
class _Runner:
    """Runs (or finds cached) the stages of one reproduction, keeping their wall-clock times."""

    stages: dict[str, Stage]
    config: Config
    scenario: object
    seed: int
    device: object
    console: Console
    progress: object
    tensorboard: bool = False
    allow_thread_change: bool = False  # a training stage resumes on another thread count
    wall: dict[str, float] = field(default_factory=dict)
    cached: list[str] = field(default_factory=list)
    resumed: list[str] = field(default_factory=list)
    ran_elsewhere: set[str] = field(default_factory=set)  # stages the parallel chains ran in this call
    ledger: Path | None = None  # the test ledger a test-set scoring appends to first
    command: str | None = None  # the command the ledger records

    def run(self, name: str) -> None:
        stage = self.stages[name]
        if stage.done:
            if name not in self.ran_elsewhere:
                self.cached.append(name)
        else:
            resumed = (stage.folder / "checkpoint.pt").is_file()
            started = time.perf_counter()
            _run_stage(stage, self)
            stage.finish(time.perf_counter() - started, resumed=resumed)
        record = stage.record()
        self.wall[name] = record["wall_seconds"]
        if record.get("resumed"):
            self.resumed.append(name)

    def evaluate(self) -> tuple[dict, dict]:
        """Every baseline's and DT's statistics on the common evaluation episode, and their delays."""
        started = time.perf_counter()
        baselines = self.stages["baselines"].folder
        methods = json.loads((baselines / "baselines.json").read_text())["methods"]
        delays = load_delays(baselines / "delays.npz")
        for name, stage_name in dt_stages(chains(self.config)).items():
            folder = self.stages[stage_name].folder
            if not (folder / "common_delays.npz").is_file():
                stats, ms = evaluate_run(folder, self.config, self.device)
                write_json(stats, folder / "common_stats.json")
                save_delays({name: ms}, folder / "common_delays.npz")
            methods[name] = json.loads((folder / "common_stats.json").read_text())
            delays[name] = load_delays(folder / "common_delays.npz")[name]
        self.wall["evaluate"] = time.perf_counter() - started
        return methods, delays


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
    tensorboard: bool = False,
    algorithm: str = "hodt",
    parallel: bool = False,
    allow_thread_change: bool = False,
    ledger: Path | None = None,
    command: str | None = None,
    reuse: Path | None = None,
) -> dict:
    """Run (or resume) every stage and write OUT/report.md and OUT/results.json.

    ``only="expert"`` (or ``"medium"``) runs just that dataset's collect, pretrain and fine-tune
    stages and writes no report: two such processes fill one OUT in parallel (they touch disjoint
    stage folders), and a final call without ``only`` finds them cached and writes the report.
    ``parallel`` does exactly that itself: the unfinished chains run in one process each
    (``hodt.reproduce.chains``) before the remaining stages. Each training stage computes with its
    config's thread count (``pretrain.threads``, ``finetune.threads``) wherever it runs;
    ``allow_thread_change`` lets one resume on another count. The test stage appends its line
    (``command``) to ``ledger`` (default ``hodt.evaluate.ledger.default_ledger``) before it scores.
    ``reuse`` (another reproduction's OUT) lends its finished stages of the same keys
    (``reuse_stages``), for example the datasets and pretraining of ``--algorithm paper``'s run.
    """
    _check_request(scenario_name, config, only)
    held_out = config.reproduce.held_out_episodes > 0 and only is None
    test = config.reproduce.test_episodes > 0 and only is None
    console = console or Console(stderr=True)
    config = seeded(config, seed)
    out = Path(out)
    stages = plan(config, scenario_name, seed, out)
    order = _stage_order(chains(config), only, held_out, test)
    reused = reuse_stages({name: stages[name] for name in order}, reuse) if reuse is not None else []
    if reused:
        console.print(f"reused from {reuse}: {', '.join(reused)}", markup=False, soft_wrap=True)
    progress = new_progress(console) if show_progress else Progress(disable=True)  # silent: a sweep task
    runner = _Runner(stages, config, SCENARIOS[scenario_name], seed, device, console, progress, tensorboard,
                     allow_thread_change, ledger=ledger, command=command)
    unfinished = [q for q in chains(config)
                  if not all(stages[f"{s}-{q}"].done for s in ("collect", "pretrain", "finetune"))]
    if parallel and only is None and len(unfinished) > 1:
        run_in_parallel(scenario_name, config, seed, out, device, unfinished, console, tensorboard,
                        allow_thread_change=allow_thread_change)
        runner.ran_elsewhere = {f"{s}-{q}" for q in unfinished for s in ("collect", "pretrain", "finetune")}
    with progress:
        total = len(order) + (0 if only else 1)  # the evaluation is a step of its own
        overall = progress.add_task("reproduce", total=total, status=scenario_name, log="unit")
        for name in order:
            progress.update(overall, status=name)
            runner.run(name)
            progress.advance(overall)
        if only is not None:
            return {"scenario": scenario_name, "only": only, "wall_seconds": runner.wall,
                    "cached_stages": runner.cached, "resumed_stages": runner.resumed}
        progress.update(overall, status="evaluate")
        methods, delays = runner.evaluate()
        progress.advance(overall)
    results = _results(scenario_name, preset, seed, config, stages, methods, runner, held_out)
    if test:
        _add_test(results, stages["test"].folder, config, scenario_name)
    if reuse is not None:
        results["reused_stages"] = {"from": str(reuse), "stages": reused}
    results = {"algorithm": algorithm, **results, "command": command or current_command(),
               "config": configuration.to_dict(config), "cpu_capability": cpu_capability(),
               "policies": ship_policies(stages, chains(config), out)}
    write_report(results, config, stages, delays, out)
    return results


def _results(scenario_name: str, preset: str, seed: int, config: Config, stages: dict[str, Stage],
             methods: dict, runner: _Runner, held_out: bool) -> dict:
    """results.json: Table II's rows, the claims on the common and the held-out episodes."""
    scenario = SCENARIOS[scenario_name]
    qualities = chains(config)
    results = {
        "scenario": scenario_name,
        "preset": preset,
        "seed": seed,
        "methods": {name: _row(methods[name], information(scenario, name))
                    for name in [*scenario.methods, *dt_stages(qualities)]},
        "claims": check_claims(scenario_name, methods),
        "chains": list(qualities),
        "finetuned_policies": {q: kept_policy(stages[f"finetune-{q}"].folder) for q in qualities},
        "wall_seconds": runner.wall,
        "cached_stages": runner.cached,
        "resumed_stages": runner.resumed,
        "protocol": protocol_record(config),
        "online_episodes": {q: _online_episodes(stages[f"finetune-{q}"].folder) for q in qualities},
        "imitation": {q: _imitation(stages[f"pretrain-{q}"].folder, dataset_policy(config, scenario, q))
                      for q in qualities},
    }
    for claim in results["claims"]:
        claim["common"] = {"value": claim["ours"], "holds": claim["holds"]}
    if held_out:
        results["held_out"] = held_out_results(stages["held-out"].folder, config, scenario_name)
        again = check_claims(scenario_name, results["held_out"]["methods"])
        for claim, on_held_out in zip(results["claims"], again, strict=True):
            claim["held_out"], claim["held_out_holds"] = on_held_out["ours"], on_held_out["holds"]
    return results


def _add_test(results: dict, folder: Path, config: Config, scenario_name: str) -> None:
    """The sealed test set's scores and every claim judged on it episode by episode."""
    results["test"] = held_out_results(folder, config, scenario_name, "test.json")
    paired = check_claims_paired(scenario_name, results["test"]["methods"])
    for claim, on_test in zip(results["claims"], paired, strict=True):
        claim["test"] = on_test


def reference_method(name: str, config: Config, scenario_name: str) -> str | None:
    """What a method is compared with episode by episode: a fine-tuned DT with its pretrained
    start, a pretrained DT with the baseline that generated its dataset; a baseline with nothing."""
    for quality in QUALITIES:
        if name == f"dt_finetuned_{quality}":
            return f"dt_pretrained_{quality}"
        if name == f"dt_pretrained_{quality}":
            return dataset_policy(config, SCENARIOS[scenario_name], quality)
    return None


def held_out_results(folder: Path, config: Config, scenario_name: str, name: str = "held_out.json") -> dict:
    """A scoring stage's scores, each method with its episode-by-episode comparison."""
    return with_references(json.loads((folder / name).read_text()), config, scenario_name)


def with_references(saved: dict, config: Config, scenario_name: str) -> dict:
    """Scores of a set of episodes (``saved["methods"]``), each method with its information label
    and its episode-by-episode comparison with its reference (``reference_method``)."""
    scenario = SCENARIOS[scenario_name]
    for name, row in saved["methods"].items():
        row["information"] = information(scenario, name)
        reference = reference_method(name, config, scenario_name)
        row["reference"] = reference
        if reference is not None:
            row.update(compare(row, saved["methods"][reference]))
    return saved


def ship_policies(stages: dict[str, Stage], qualities, out: Path) -> dict[str, dict]:
    """Copy every scored DT (model.pt, config.json) to ``OUT/policies/<name>/``, so that the report
    ships what it scored: ``hodt rescore`` and ``hodt evaluate --run`` take these folders."""
    shipped = {}
    for name, stage_name in dt_stages(qualities).items():
        target = out / "policies" / name
        target.mkdir(parents=True, exist_ok=True)
        for file in ("model.pt", "config.json"):
            with atomic_path(target / file) as tmp:
                shutil.copyfile(stages[stage_name].folder / file, tmp)
        shipped[name] = {"folder": f"policies/{name}", "model_sha256": file_sha256(target / "model.pt"),
                         "stage": stages[stage_name].folder.name}
    return shipped


def protocol_record(config: Config) -> dict:
    """The episodes of each seed role besides training: development (the common episode and the
    held-out episodes: where defaults are chosen and curves looked at) and the sealed test set."""
    r, e = config.reproduce, config.evaluation
    return {"development": {"common": {"seed": e.seed, "episodes": e.episodes},
                            "seed": r.held_out_seed, "episodes": r.held_out_episodes},
            "test": {"purpose": "test", "seed": r.test_seed, "episodes": r.test_episodes}}


def _online_episodes(run_dir: Path) -> int | None:
    """Every episode a fine-tuning run played in the network (exploration and validation)."""
    summary = json.loads((Path(run_dir) / "summary.json").read_text())
    return summary.get("online_episodes", {}).get("total")


def _imitation(run_dir: Path, teacher: str) -> dict | None:
    """The pretrained DT's imitation measures of ``teacher`` at its last epoch
    (``hodt.evaluate.imitation``), or None for a run that logged none."""
    lines = (Path(run_dir) / "metrics.jsonl").read_text().splitlines()
    last = json.loads(lines[-1]) if lines else {}
    measures = {key.removeprefix("imitation_"): value for key, value in last.items()
                if key.startswith("imitation_")}
    return {"teacher": teacher, **measures} if measures else None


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


ROW_KEYS = ("mean_ms", "p90_ms", "p99_ms", "delivered_mean_ms", "delivered", "undelivered")


def _row(stats: dict, information: str) -> dict:
    """A method's line of Table II (every packet counted; ``delivered_mean_ms`` is the paper's
    delivered-only mean) and the information it decides on (genie, delayed or local)."""
    return {**{key: stats.get(key) for key in ROW_KEYS}, "information": information}


def information(scenario, name: str) -> str:
    """What ``name`` decides on: a baseline's label from the registry (``unlabelled`` where a
    scenario gives none); a DT is local."""
    if name in scenario.methods:
        return scenario.information.get(name, "unlabelled")
    return DT_INFORMATION


def _baselines(stage: Stage, c: _Runner) -> None:
    run_baselines(c.config, c.scenario, list(c.scenario.methods), c.device, stage.folder, c.console,
                  progress=c.progress)


def teacher_config(config: Config, collect_inputs: dict) -> Config:
    """The config a collect stage's teacher plays under: ``config`` with the datasets' own WMMSE
    polish (``reproduce.dataset_polish_sweeps``) when the stage has one."""
    if "polish_sweeps" not in collect_inputs:
        return config
    return configuration.override(config, "baselines.wmmse_polish_sweeps", collect_inputs["polish_sweeps"])


def _collect(stage: Stage, c: _Runner) -> None:
    quality, policy = stage.name.partition("-")[2], stage.inputs["policy"]
    stage.folder.mkdir(parents=True, exist_ok=True)
    slots = getattr(c.config, c.scenario.section).traffic.slots
    task = c.progress.add_task(f"collect {quality}", total=slots, status=policy)
    dataset = collect(teacher_config(c.config, stage.inputs), c.scenario, policy, stage.inputs["episodes"],
                      c.seed, c.device,
                      on_slot=lambda slot: c.progress.update(task, completed=slot),
                      action_noise=stage.inputs.get("action_noise", 0.0))
    save(dataset, stage.folder / "dataset.h5")
    c.progress.remove_task(task)


def _fresh_or_resumed(folder: Path) -> bool:
    """True when the training run in ``folder`` resumes; an interrupted start with nothing to
    resume from is removed."""
    resume = (folder / "checkpoint.pt").is_file()
    if folder.exists() and not resume:
        shutil.rmtree(folder)
    return resume


def _pretrain(stage: Stage, c: _Runner) -> None:
    dataset = c.stages[f"collect-{stage.name.partition('-')[2]}"].folder / "dataset.h5"
    resume = _fresh_or_resumed(stage.folder)
    pretrain(c.config, dataset, stage.folder, c.device, resume=resume, console=c.console, progress=c.progress,
             tensorboard=c.tensorboard, allow_thread_change=c.allow_thread_change)


def _finetune(stage: Stage, c: _Runner) -> None:
    quality = stage.name.partition("-")[2]
    resume = _fresh_or_resumed(stage.folder)
    finetune(c.config, stage.folder, c.device, pretrained=c.stages[f"pretrain-{quality}"].folder,
             dataset_path=c.stages[f"collect-{quality}"].folder / "dataset.h5", resume=resume,
             console=c.console, progress=c.progress, tensorboard=c.tensorboard,
             allow_thread_change=c.allow_thread_change)


def score_methods(config: Config, scenario, baselines: list[str], models: dict[str, Path], seed: int,
                  episodes: int, purpose: str, device, progress, label: str) -> dict[str, dict]:
    """Each baseline and each DT (name -> model.pt) on episodes 0..episodes-1 of (``purpose``,
    ``seed``), episode by episode, one progress bar per method."""
    slots = getattr(config, scenario.section).traffic.slots
    scored: dict[str, dict] = {}
    for name in [*baselines, *models]:
        task = progress.add_task(f"{label} {name}", total=slots, status=f"{episodes} episodes")

        def on_slot(slot, task=task):
            progress.update(task, completed=slot)

        if name in models:
            scored[name] = score_run(models[name], config, seed, episodes, device, on_slot, purpose)
        else:
            scored[name] = score_baseline(config, scenario, name, seed, episodes, device, on_slot, purpose)
        progress.remove_task(task)
    return scored


def _score_held_out(stage: Stage, c: _Runner) -> None:
    """Every method on a set of further episodes: the held-out (development) or the test set; a
    test-set scoring is a line in the test ledger before it starts."""
    seed, episodes = stage.inputs["seed"], stage.inputs["episodes"]
    purpose = stage.inputs.get("purpose", "evaluation")
    models = {name: c.stages[stage_name].folder / "model.pt"
              for name, stage_name in dt_stages(chains(c.config)).items()}
    methods = [*c.scenario.methods, *models]
    sealed = contextlib.nullcontext({}) if purpose != "test" else scoring_test(
        c.ledger or default_ledger(stage.folder.parents[1]), scenario=c.scenario.name, key=stage.key,
        seed=seed, episodes=episodes, methods=methods, what="hodt reproduce: the test stage",
        command=c.command)
    with sealed as line, stage_progress(c.console, c.progress) as progress:
        scored = score_methods(c.config, c.scenario, list(c.scenario.methods), models, seed, episodes,
                               purpose, c.device, progress, stage.name)
    slots = getattr(c.config, c.scenario.section).traffic.slots
    summary = {"purpose": purpose, "seed": seed, "episodes": episodes, "slots": slots, "methods": scored,
               **({"ledger": line} if line else {})}
    write_json(summary, stage.folder / ("test.json" if stage.name == "test" else "held_out.json"))


# the function that runs each kind of stage
_STAGE_KINDS = {"baselines": _baselines, "collect": _collect, "pretrain": _pretrain, "finetune": _finetune,
                "held-out": _score_held_out, "test": _score_held_out}


def _run_stage(stage: Stage, c: _Runner) -> None:
    kind = stage.name if stage.name in _STAGE_KINDS else stage.name.partition("-")[0]
    _STAGE_KINDS[kind](stage, c)
