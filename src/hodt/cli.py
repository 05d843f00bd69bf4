"""The ``hodt`` command line. User mistakes end in one line on stderr and exit code 2.

Every path a command writes is checked before any work starts, and every size it would allocate
against the machine's memory; an OS error during a run (a full disk, a permission) is one line
too, and the last good checkpoint stays valid for ``--resume``. A command holds a lock on its
output while it works; SIGTERM, SIGHUP and SIGINT end it as Ctrl-C does, and it names the command
that continues.
"""

from __future__ import annotations

import functools
import json
import os
import shlex
import signal
import sys
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import torch
import typer
from rich.console import Console

from hodt import checkpoint, files
from hodt import config as configuration
from hodt.errors import UserError
from hodt.evaluate.ledger import current_command, default_ledger, source_commit
from hodt.progress import new_progress
from hodt.scenarios import SCENARIOS, config_layers, load_config
from hodt.scenarios import get as get_scenario

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Hybrid offline-online multi-agent decision transformers for wireless networks.",
)
config_app = typer.Typer(no_args_is_help=True, help="Inspect the resolved configuration.")
app.add_typer(config_app, name="config")


class _Interrupted(Exception):
    """Ctrl-C inside a command (the parser would otherwise swallow the KeyboardInterrupt)."""


def _command(group: typer.Typer = app, name: str | None = None):
    """Register a command whose Ctrl-C reaches ``main`` as ``_Interrupted``."""

    def register(function):
        @functools.wraps(function)
        def run(*args, **kwargs):
            try:
                return function(*args, **kwargs)
            except KeyboardInterrupt:
                raise _Interrupted from None

        group.command(name=name)(run)
        return function

    return register


def resolve_device(name: str) -> torch.device:
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise UserError(f"unknown device {name!r}; use cpu, cuda or cuda:N") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise UserError(f"device {name!r} requested but CUDA is not available here; use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise UserError(f"device {name!r} does not exist; {torch.cuda.device_count()} CUDA device(s)")
    elif device.type != "cpu":
        raise UserError(f"unsupported device {name!r}; use cpu, cuda or cuda:N")
    return device


ScenarioArg = Annotated[str, typer.Argument(help=f"which network: {', '.join(SCENARIOS)}")]
Preset = Annotated[str, typer.Option(help="configuration preset: quick (minutes) or paper (hours)")]
Sets = Annotated[list[str] | None, typer.Option("--set", help="override a config field, FIELD=VALUE")]
Device = Annotated[str, typer.Option(help="cpu, cuda or cuda:N")]
Force = Annotated[bool, typer.Option(help="replace the results already in --out")]
Ledger = Annotated[Path | None, typer.Option(
    help="the test ledger every scoring of sealed test episodes appends its line to first (default: "
    "docs/results/test-ledger.jsonl for an --out inside docs/results, else OUT/test-ledger.jsonl)")]
Reuse = Annotated[Path | None, typer.Option(
    help="another reproduction's --out (a sweep's, for hodt sweep) whose finished baselines, datasets, "
    "pretraining and fine-tuning of the same stage keys this one links instead of recomputing "
    "(--algorithm paper's run from hodt's datasets and pretraining)")]
AllowThreadChange = Annotated[bool, typer.Option(
    help="let --resume continue a training run on another thread count (pretrain.threads, finetune.threads) "
    "than it computed with: its weights then differ from an uninterrupted run's")]


@app.callback()
def _root() -> None:
    """hodt: simulators, baselines and decision-transformer training for wireless MARL."""


def _tensor_bytes(node, depth: int = 2) -> int:
    """Bytes of the tensors an object holds, looking ``depth`` levels into its attributes."""
    total = 0
    for value in vars(node).values():
        if isinstance(value, torch.Tensor):
            total += value.element_size() * value.nelement()
        elif depth and hasattr(value, "__dict__") and not isinstance(value, type):
            total += _tensor_bytes(value, depth - 1)
    return total


def _episode_bytes(config, spec, purpose: str, device) -> tuple[int, object]:
    """Simulator state and packet records of one episode, from a one-episode probe; the probe's
    first observation."""
    env = spec.make_env(config, purpose, 0, range(1), device)
    observation = env.reset()
    traffic = getattr(config, spec.section).traffic
    packets = traffic.slots * env.num_agents * max(1.0, traffic.arrival_rate_pps * traffic.slot_s)
    return _tensor_bytes(env) + int(packets) * 4 * 8 * 2, observation


def _check_collect_memory(config, spec, episodes: int, device) -> None:
    """What ``collect`` records (kept per slot, then stacked: three copies at the peak) and the
    simulator's state, against the available memory."""
    state, observation = _episode_bytes(config, spec, "dataset", device)
    slots = getattr(config, spec.section).traffic.slots
    recorded = observation.own.nelement() + observation.neighbors.nelement()  # float32 each
    per_slot = 4 * recorded + 26 * observation.own.shape[1]  # and action, reward, return-to-go
    estimate = episodes * (3 * slots * per_slot + 2 * state)
    advice = "collect fewer --episodes or lower --slots" if episodes > 1 else "lower --slots"
    files.check_memory(estimate, f"collecting {episodes} episodes", advice)


def _check_baselines_memory(config, spec, device) -> None:
    """The batched simulators and the per-agent solver state (WMMSE: a few K x K matrices per
    episode) of the episodes ``baselines`` plays together, and what it keeps of every episode (its
    actions and packet delays), against the available memory."""
    from hodt.evaluate.scoring import episode_batches

    state, observation = _episode_bytes(config, spec, "evaluation", device)
    agents = observation.own.shape[1]
    episodes = config.evaluation.episodes
    together = max(len(batch) for batch in episode_batches(config, spec, episodes))
    traffic = getattr(config, spec.section).traffic
    kept = traffic.slots * agents * 8 * (1 + 4 * max(1.0, traffic.arrival_rate_pps * traffic.slot_s))
    estimate = together * (4 * state + 16 * 8 * agents * agents) + episodes * int(kept)
    files.check_memory(estimate, f"{episodes} evaluation episodes ({together} played together)",
                       f"pass fewer --episodes, a lower --set evaluation.batch_gib or a lower "
                       f"{spec.slots_field}")


def _methods(spec, chosen: list[str] | None) -> list[str]:
    return [spec.check_method(name) for name in chosen or spec.methods]


@_command()
def baselines(
    scenario: ScenarioArg,
    eval_seed: Annotated[int | None, typer.Option(help="evaluation seed (default: the config's)")] = None,
    episodes: Annotated[int | None, typer.Option(help="evaluation episodes, batched")] = None,
    slots: Annotated[int | None, typer.Option(help="slots per episode")] = None,
    out: Annotated[Path | None, typer.Option(help="output folder")] = None,
    device: Device = "cpu",
    method: Annotated[list[str] | None, typer.Option(help="run only these methods (repeatable)")] = None,
    force: Force = False,
    preset: Preset = "quick",
    set_: Sets = None,
) -> None:
    """Score every classical baseline on the common evaluation episode(s)."""
    from hodt.evaluate.baselines import print_table, run_baselines

    spec = get_scenario(scenario)
    overrides = configuration.parse_assignments(set_ or [])
    for path, value in (("evaluation.seed", eval_seed), ("evaluation.episodes", episodes),
                        (spec.slots_field, slots)):
        if value is not None:
            overrides[path] = value
    config = load_config(preset, overrides, scenario)
    methods = _methods(spec, method)
    torch_device = resolve_device(device)
    out = out or Path("results") / f"baselines-{spec.name}"
    files.check_output_folder(out)
    _refuse_existing_baselines(out, force)
    _check_baselines_memory(config, spec, torch_device)
    files.lock_output(out)
    _refuse_existing_baselines(out, force)  # written by a command that held the lock until now
    console = Console(stderr=True)
    summary = run_baselines(config, spec, methods, torch_device, out, console)
    print_table(summary, Console())
    console.print(f"wrote {out / 'baselines.json'} and the delay plot in {out}")


def _refuse_existing_baselines(out: Path, force: bool) -> None:
    if (out / "baselines.json").exists() and not force:
        raise UserError(f"--out {out} already holds baselines.json; pass --force to replace it or choose "
                        "another --out")


def _refuse_existing_dataset(out: Path, force: bool) -> None:
    if out.exists() and not force:
        raise UserError(f"--out {out} already exists; pass --force to replace it or choose another --out")


def _collect_config(scenario: str, policy: str, episodes: int, slots, dataset_seed: int, preset, set_):
    spec = get_scenario(scenario)
    overrides = configuration.parse_assignments(set_ or [])
    if slots is not None:
        overrides[spec.slots_field] = slots
    if episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {episodes}")
    if not 0 <= dataset_seed <= configuration.MAX_SEED:
        raise UserError(f"--dataset-seed must be in [0, 2^63 - 1], got {dataset_seed}")
    config = load_config(preset, overrides, scenario)
    spec.check_method(policy, "policy")
    return spec, config


Algorithm = Annotated[
    str, typer.Option(help="fine-tuning algorithm: hodt (the defaults) or paper (the paper's fine-tuning "
                           "of the same starts)")
]
TensorBoard = Annotated[
    bool, typer.Option(help="also write TensorBoard event files beside metrics.jsonl (extra: tensorboard)")
]


@_command()
def collect(
    scenario: ScenarioArg,
    policy: Annotated[str, typer.Option(help="behavior policy: a method name of `hodt baselines`")],
    episodes: Annotated[int, typer.Option(help="episodes to record (batched)")],
    out: Annotated[Path, typer.Option(help="HDF5 file to write")],
    slots: Annotated[int | None, typer.Option(help="slots per episode")] = None,
    dataset_seed: Annotated[int, typer.Option(help="dataset seed (streams disjoint from evaluation)")] = 0,
    action_noise: Annotated[float, typer.Option(
        help="share of queued agent-slots played at random, the policy's choice kept as the label")] = 0.0,
    device: Device = "cpu",
    force: Annotated[bool, typer.Option(help="replace an existing dataset at --out")] = False,
    preset: Preset = "quick",
    set_: Sets = None,
) -> None:
    """Record an offline dataset: what each agent saw, did and received under a baseline."""
    from hodt.data.dataset import collect as collect_dataset
    from hodt.data.dataset import save

    spec, config = _collect_config(scenario, policy, episodes, slots, dataset_seed, preset, set_)
    torch_device = resolve_device(device)
    files.check_output_file(out)
    _refuse_existing_dataset(out, force)
    _check_collect_memory(config, spec, episodes, torch_device)
    files.lock_output(out)
    _refuse_existing_dataset(out, force)  # written by a command that held the lock until now
    console = Console(stderr=True)
    with new_progress(console) as progress:
        task = progress.add_task(f"{policy} x {episodes}", total=getattr(config, spec.section).traffic.slots,
                                 status="")
        dataset = collect_dataset(
            config,
            spec,
            policy,
            episodes,
            dataset_seed,
            torch_device,
            on_slot=lambda slot: progress.update(task, completed=slot),
            action_noise=action_noise,
        )
    save(dataset, out)
    returns = dataset.episode_returns
    console.print(
        f"wrote {out}: {episodes} episodes x {dataset.shape[1]} slots x {dataset.shape[2]} agents, "
        f"mean per-agent return {returns.mean():.4g}"
    )


def _check_dataset(path: Path | None, flag: str = "--dataset") -> None:
    if path is None:
        return
    if path.is_dir():
        raise UserError(f"{flag} {path} is a directory; give the .h5 file that `hodt collect --out` wrote")
    if not path.exists():
        raise UserError(f"{flag} {path} does not exist")


@_command()
def pretrain(
    dataset: Annotated[Path, typer.Option(help="HDF5 dataset from `hodt collect`")],
    out: Annotated[Path, typer.Option(help="run folder")],
    resume: Annotated[bool, typer.Option(help="continue the run in --out")] = False,
    allow_thread_change: AllowThreadChange = False,
    tensorboard: TensorBoard = False,
    device: Device = "cpu",
    preset: Preset = "quick",
    set_: Sets = None,
) -> None:
    """Offline pretraining of the decision transformer with cross-entropy."""
    from hodt.train.pretrain import pretrain as run_pretrain

    config = configuration.load(preset, configuration.parse_assignments(set_ or []))
    torch_device = resolve_device(device)
    _check_dataset(dataset)
    files.check_output_folder(out)
    checkpoint.check_run_folder(out, resume)
    files.lock_output(out)
    summary = run_pretrain(config, dataset, out, torch_device, resume=resume, tensorboard=tensorboard,
                           allow_thread_change=allow_thread_change)
    final = summary["final"]
    delay = final["eval_mean_delay_ms"]
    delay_text = "no packet delivered" if delay is None else f"{delay:.1f} ms"
    Console().print(
        f"pretrained on {summary['scenario']}/{summary['dataset_policy']}: eval mean delay "
        f"{delay_text}, return {final['eval_return']:.4g} "
        f"(dataset average {summary['dataset_average_return']:.4g}); "
        f"{summary['wall_seconds']:.0f} s; run in {out}"
    )


def _pretrained_scenario(from_: Path) -> str:
    from hodt.models.io import policy_info

    if from_.is_file():
        raise UserError(f"--from {from_} is a file; give the run folder of a finished `hodt pretrain`")
    if not (from_ / "model.pt").is_file():
        raise UserError(f"--from {from_}: no model.pt there; point it at a finished `hodt pretrain` run")
    return policy_info(from_ / "model.pt")["scenario"]


def condition_overrides(overrides: dict, scenario_name: str) -> dict:
    """The user's ``--set`` fields that move the network a pretrained policy is fine-tuned at
    (``Scenario.condition_fields``: its size, its load)."""
    scenario = SCENARIOS[scenario_name]
    paths = {f"{scenario.section}.{name}" for name in scenario.condition_fields}
    return {key: value for key, value in overrides.items() if key in paths}


def _refuse_replaced_settings(from_: Path, overrides: dict, scenario_name: str) -> None:
    """Fine-tuning ``--from`` a run keeps that run's model, pretraining and scenario section but
    for the condition fields: a ``--set`` of any other field there is refused, naming it (and what
    it would change in the trained policy's shape)."""
    from hodt.models.io import load_policy

    scenario = SCENARIOS[scenario_name]
    owned = ("model.", "pretrain.", f"{scenario.section}.")
    moved = condition_overrides(overrides, scenario_name)
    replaced = {key: value for key, value in overrides.items() if key.startswith(owned) and key not in moved}
    if not replaced or not (from_ / "model.pt").is_file():
        return  # a missing model.pt is refused where the run is read
    _, state = load_policy(from_ / "model.pt")
    trained_config = configuration.from_dict(configuration.Config, json.loads(state["config"]))
    replaced = _changes(trained_config, replaced)
    if not replaced:
        return
    policy = f"the policy in {from_}"
    _refuse_reshaping(state["model_config"], trained_config, replaced, scenario_name, policy)
    movable = ", ".join(f"{scenario.section}.{name}" for name in scenario.condition_fields)
    key = next(iter(replaced))
    raise UserError(f"--set {key}: fine-tuning --from {from_} keeps its model, pretraining and "
                    f"{scenario_name} settings (all but {movable}), so it would change nothing; drop it, or "
                    "pretrain with it")


@_command()
def finetune(
    out: Annotated[Path, typer.Option(help="run folder")],
    from_: Annotated[
        Path | None, typer.Option("--from", help="pretrained run folder (`hodt pretrain --out`)")
    ] = None,
    scratch: Annotated[
        str | None, typer.Option(help="train online from a random init on this scenario instead")
    ] = None,
    dataset: Annotated[
        Path | None, typer.Option(help="offline dataset for the anchors (default: the pretrained run's)")
    ] = None,
    resume: Annotated[bool, typer.Option(help="continue the run in --out")] = False,
    allow_thread_change: AllowThreadChange = False,
    tensorboard: TensorBoard = False,
    device: Device = "cpu",
    preset: Preset = "quick",
    algorithm: Algorithm = "hodt",
    set_: Sets = None,
) -> None:
    """Online fine-tuning with the hybrid loss and twin critics (or online training from scratch)."""
    from hodt.train.finetune import finetune as run_finetune

    if (from_ is None) == (scratch is None):
        raise UserError("give exactly one of --from PRETRAINED_RUN and --scratch SCENARIO")
    if scratch is not None and dataset is not None:
        raise UserError("--dataset gives the anchors of a pretrained run's fine-tuning; training from "
                        "--scratch has no anchors and would ignore it: drop --dataset, or fine-tune --from a "
                        "pretrained run")
    scenario_name = get_scenario(scratch).name if scratch else _pretrained_scenario(from_)
    overrides = configuration.parse_assignments(set_ or [])
    config = load_config(preset, overrides, scenario_name, algorithm)
    if from_:
        _refuse_replaced_settings(from_, overrides, scenario_name)
    torch_device = resolve_device(device)
    _check_dataset(dataset)
    files.check_output_folder(out)
    checkpoint.check_run_folder(out, resume)
    files.lock_output(out)
    summary = run_finetune(
        config,
        out,
        torch_device,
        pretrained=from_,
        scratch_scenario=scratch,
        dataset_path=dataset,
        resume=resume,
        tensorboard=tensorboard,
        moved=condition_overrides(overrides, scenario_name) if from_ else None,
        allow_thread_change=allow_thread_change,
    )
    final = summary["final"]
    delay = final["mean_ms"]
    delay_text = "no packet delivered" if delay is None else f"{delay:.1f} ms"
    Console().print(
        f"{summary['stage']} on {summary['scenario']}/{summary['dataset_policy']}: eval mean delay "
        f"{delay_text}, return {final['return']:.4g}; {summary['wall_seconds']:.0f} s; run in {out}"
    )


def _check_run_scenario(run: Path, scenario: str) -> None:
    """Refuse a run folder whose ``model.pt`` belongs to another scenario than its config.json."""
    path = run / "config.json"
    if not path.is_file():
        return
    try:
        identity = json.loads(path.read_text())
    except (OSError, ValueError):
        raise UserError(f"{path} is not readable JSON; the run folder is damaged") from None
    declared = identity.get("scenario") or identity.get("dataset_scenario")
    if declared is not None and declared != scenario:
        raise UserError(f"--run {run}: model.pt is a {scenario} policy but config.json says {declared}; "
                        "the folder mixes two runs")


# what scoring a trained policy reads besides its scenario's section and evaluation.*
_SCORING_MODEL_FIELDS = ("model.decoding", "model.silence_threshold", "model.inference_precision",
                         "model.cap_return_to_go", "model.extrapolate_return_to_go")


def _changes(config, overrides: dict) -> dict:
    """The ``--set`` fields whose value differs from ``config``'s (the same value changes nothing
    and is accepted wherever a field is fixed)."""
    return {key: value for key, value in overrides.items()
            if configuration.override(config, key, value) != config}


def _refuse_unscored_settings(overrides: dict, section: str) -> None:
    """Refuse a ``--set`` that scoring a trained policy does not read (it would change nothing)."""
    for key in overrides:
        if not key.startswith((f"{section}.", "model.", "evaluation.")) or \
                key == "model.dropout":
            raise UserError(f"--set {key}: scoring a trained policy reads only the {section}.*, evaluation.* "
                            f"and {', '.join(_SCORING_MODEL_FIELDS)} settings, so it would change nothing")


def _refuse_reshaping(trained: dict, config, overrides: dict, scenario_name: str, policy: str) -> None:
    """Refuse, naming the field, a ``--set`` that ``policy`` (a trained DT of shape ``trained``,
    trained under ``config``) cannot take: one that changes its inputs, outputs or architecture
    (``SHAPE_FIELDS``), or episodes longer than its slot embedding covers."""
    from hodt.scenarios import SHAPE_FIELDS, policy_shape

    section = SCENARIOS[scenario_name].section
    for key, value in overrides.items():
        if not key.startswith((f"{section}.", "model.")):
            continue
        candidate = configuration.override(config, key, value)
        configuration.validate(candidate)
        shape = policy_shape(candidate, scenario_name)
        changed = [f"{name} {trained[name]} -> {shape[name]}" for name in SHAPE_FIELDS
                   if shape[name] != trained[name]]
        if changed:
            raise UserError(f"--set {key}={value} changes {', '.join(changed)}, which {policy} cannot take; "
                            f"train a new policy with it (hodt pretrain --set {key}={value})")
        if shape["max_slots"] > trained["max_slots"]:
            most = trained["max_slots"]
            raise UserError(f"--set {key}={value}: episodes of {shape['max_slots']} slots are longer than "
                            f"the {most} {policy} was trained on (its slot embedding); give at most {most}")


def _load_run(run: Path):
    from hodt.models.io import load_policy

    if run.is_file():
        raise UserError(f"--run {run} is a file; give the run folder that holds model.pt")
    if not (run / "model.pt").is_file() and (run / "checkpoint.pt").is_file():
        raise UserError(f"--run {run} has not finished: a run writes its model.pt when it ends; wait for it, "
                        "or finish it with --resume")
    if not (run / "model.pt").is_file():
        raise UserError(f"--run {run}: no model.pt there; point it at a `hodt pretrain` or `finetune` run")
    model, state = load_policy(run / "model.pt")
    _check_run_scenario(run, state["scenario"])
    return model, state


@_command()
def evaluate(
    run: Annotated[Path, typer.Option(help="run folder holding model.pt")],
    out: Annotated[Path | None, typer.Option(help="output folder (default: the run folder)")] = None,
    eval_seed: Annotated[int | None, typer.Option(help="evaluation seed (default: the run's)")] = None,
    episodes: Annotated[int | None, typer.Option(help="evaluation episodes")] = None,
    purpose: Annotated[str, typer.Option(
        help="seed purpose of the episodes: evaluation, or test for the retired test seed 0 (development "
        "episodes now); sealed test episodes are refused")] = "evaluation",
    set_: Sets = None,
    device: Device = "cpu",
) -> None:
    """Score a trained policy on the common evaluation episode, like `hodt baselines`; `--set`
    changes the run's config (e.g. model.decoding=hierarchical)."""
    from hodt.envs.seeding import check_not_sealed
    from hodt.evaluate.baselines import print_table
    from hodt.evaluate.scoring import evaluate_model

    model, state = _load_run(run)
    if (run / "checkpoint.pt").is_file() and not (run / "summary.json").is_file():
        Console(stderr=True).print(
            f"note: {run} has not finished; its model.pt is the policy kept at its last checkpoint",
            soft_wrap=True,
        )
    config = configuration.from_dict(configuration.Config, json.loads(state["config"]))
    overrides = configuration.parse_assignments(set_ or [])
    changes = _changes(config, overrides)
    _refuse_unscored_settings(changes, SCENARIOS[state["scenario"]].section)
    _refuse_reshaping(state["model_config"], config, changes, state["scenario"], f"the policy in {run}")
    if eval_seed is not None:
        config = configuration.override(config, "evaluation.seed", eval_seed)
    if episodes is not None:
        config = configuration.override(config, "evaluation.episodes", episodes)
    for path, value in overrides.items():
        config = configuration.override(config, path, value)
    configuration.validate(config)
    if purpose not in ("evaluation", "test"):
        raise UserError(f"--purpose must be evaluation or test, got {purpose!r}")
    check_not_sealed(purpose, config.evaluation.seed)
    torch_device = resolve_device(device)
    out = out or run
    files.check_output_folder(out)
    files.lock_output(out)
    result = evaluate_model(model.to(torch_device), config, state["scenario"], state["target_return"],
                            torch_device, purpose=purpose)
    spec = SCENARIOS[state["scenario"]]
    name = f"dt_{state.get('stage', 'pretrained')}_{state['dataset_policy']}"
    stats = {key: result[key] for key in ("mean_ms", "p90_ms", "p99_ms", "delivered_mean_ms", "delivered",
                                          "undelivered")}
    summary = {
        "scenario": spec.name,
        "purpose": purpose,
        "seed": config.evaluation.seed,
        "episodes": config.evaluation.episodes,
        "slots": getattr(config, spec.section).traffic.slots,
        "methods": {name: stats},
        "return": result["return"],
    }
    files.write_json(summary, out / "evaluation.json")
    print_table(summary, Console())
    Console(stderr=True).print(f"wrote {out / 'evaluation.json'}")


def _print_claims(claims: list[dict]) -> None:
    from hodt.report.claims import percent

    for claim in claims:
        mark = "yes" if claim["holds"] else "no "
        held_out = ""
        if "held_out" in claim:
            there = "holds" if claim["held_out_holds"] else "fails"
            held_out = f"; held-out episodes {percent(claim['held_out'])}, {there}"
        if "test" in claim:
            test = claim["test"]
            verdict = ("holds, robust" if test["robust"] else "holds") if test["holds"] else "fails"
            low, high = test["ci95"] or (None, None)
            interval = "" if low is None else f" [{percent(low)}, {percent(high)}]"
            held_out += f"; test set {percent(test['geometric'])}{interval}, {verdict}"
        Console().print(
            f"[{mark}] {claim['text']}: {percent(claim['ours'])} (paper {percent(claim['paper'])}){held_out}",
            markup=False,
        )


@_command()
def reproduce(
    scenario: ScenarioArg,
    preset: Preset = "quick",
    train_seed: Annotated[int, typer.Option(help="training seed: datasets, initialization, exploration")] = 0,
    out: Annotated[Path | None, typer.Option(help="output folder (default results/reproduce-...)")] = None,
    device: Device = "cpu",
    only: Annotated[
        str | None,
        typer.Option(
            help="run only the expert or the medium chain (collect, pretrain, fine-tune), no report: "
            "two such processes fill one --out in parallel; a last call without --only writes the report"
        ),
    ] = None,
    tensorboard: TensorBoard = False,
    algorithm: Algorithm = "hodt",
    parallel: Annotated[
        bool, typer.Option(help="run the expert and medium chains in two processes, one thread each "
                                "(on a machine with 2 or more cores)")
    ] = True,
    allow_thread_change: AllowThreadChange = False,
    ledger: Ledger = None,
    reuse: Reuse = None,
    set_: Sets = None,
) -> None:
    """The whole pipeline: baselines, datasets, pretraining, fine-tuning, evaluation, report."""
    from hodt.reproduce.pipeline import reproduce as run_reproduce

    if not 0 <= train_seed <= configuration.MAX_SEED:
        raise UserError(f"--train-seed must be in [0, 2^63 - 1], got {train_seed}")
    spec = get_scenario(scenario)
    config = load_config(preset, configuration.parse_assignments(set_ or []), scenario, algorithm)
    torch_device = resolve_device(device)
    reuse = _reused_folder(reuse)
    suffix = "" if algorithm == "hodt" else f"-{algorithm}"
    out = out or Path("results") / f"reproduce-{scenario}-{preset}{suffix}-seed{train_seed}"
    files.check_output_folder(out)
    _lock_reproduction(out, config, only)
    results = run_reproduce(scenario, config, train_seed, out, torch_device, preset=preset, only=only,
                            tensorboard=tensorboard, algorithm=algorithm,
                            parallel=parallel and (os.cpu_count() or 1) > 1,
                            allow_thread_change=allow_thread_change,
                            ledger=ledger or default_ledger(out), command=current_command(),
                            reuse=reuse)
    if only is not None:
        Console(stderr=True).print(f"{only} chain done in {out}: {results['wall_seconds']}", markup=False)
        return
    from hodt.evaluate.baselines import print_table

    section = getattr(config, spec.section)
    print_table(
        {
            "scenario": scenario,
            "seed": config.evaluation.seed,
            "episodes": config.evaluation.episodes,
            "slots": section.traffic.slots,
            "methods": results["methods"],
        },
        Console(),
    )
    _print_claims(results["claims"])
    Console(stderr=True).print(f"wrote {out / 'report.md'} and {out / 'results.json'}")


def _reused_folder(reuse: Path | None) -> Path | None:
    if reuse is not None and not (reuse / "stages").is_dir():
        raise UserError(f"--reuse {reuse}: no stages/ there; give a hodt reproduce --out folder")
    return reuse


def _reused_sweep(reuse: Path | None) -> Path | None:
    if reuse is not None and not any(reuse.glob("seed_*/stages")):
        raise UserError(f"--reuse {reuse}: no seed_<s>/stages/ there; give a hodt sweep --out folder")
    return reuse


def _lock_reproduction(out: Path, config, only: str | None) -> None:
    """One chain's lock for ``--only CHAIN`` (two chains fill one --out side by side); every lock
    for a whole reproduction, whose chain processes run under it."""
    from hodt.reproduce.pipeline import chains

    if only is None:
        files.lock_output(out)
    for chain in (chains(config) if only is None else (only,)):
        files.lock_output(out, part=chain)


@_command()
def rescore(
    report: Annotated[Path, typer.Argument(help="a report folder: `hodt reproduce --out`, or one under "
                                                "docs/results")],
    out: Annotated[Path | None, typer.Option(help="output folder (default: the report folder)")] = None,
    device: Device = "cpu",
    ledger: Ledger = None,
) -> None:
    """Score a report's shipped policies and the baselines again on the current protocol's episodes,
    without training; compare every number with the report's."""
    from hodt.reproduce.rescore import rescore as run_rescore

    if not report.is_dir():
        raise UserError(f"{report}: no such report folder")
    out = out or report
    files.check_output_folder(out)
    torch_device = resolve_device(device)
    files.lock_output(out)
    results = run_rescore(report, out, torch_device, ledger or default_ledger(out), current_command(),
                          Console(stderr=True))
    for name, row in results["agreement"].items():
        if row["compared"]:
            print(f"{name}: {row['bit_identical']} of {row['compared']} methods bit-identical to the report; "
                  f"largest relative difference {100 * row['largest_relative_difference']:.3g}%")
        else:
            print(f"{name}: {row['note']}")
    _print_claims(results["claims"])
    Console(stderr=True).print(f"wrote {out / 'rescored.md'} and {out / 'rescored.json'}")


@_command()
def sweep(
    scenario: ScenarioArg,
    seeds: Annotated[int, typer.Option(help="independent reproductions (training seeds 0..N-1)")] = 3,
    preset: Preset = "quick",
    address: Annotated[
        str | None, typer.Option(help="an existing Ray cluster (default: a local Ray)")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="output folder (default results/sweep-...)")] = None,
    device: Device = "cpu",
    algorithm: Algorithm = "hodt",
    ledger: Ledger = None,
    reuse: Reuse = None,
    set_: Sets = None,
) -> None:
    """Many reproductions as Ray tasks; every claim with a two-stage interval over seeds and episodes."""
    from hodt.reproduce.sweep import sweep as run_sweep

    get_scenario(scenario)
    overrides = configuration.parse_assignments(set_ or [])
    resolve_device(device)
    reuse = _reused_sweep(reuse)
    suffix = "" if algorithm == "hodt" else f"-{algorithm}"
    out = out or Path("results") / f"sweep-{scenario}-{preset}{suffix}"
    files.check_output_folder(out)
    files.lock_output(out)
    console = Console(stderr=True)
    summary = run_sweep(
        scenario,
        seeds,
        preset,
        overrides,
        out,
        device,
        address,
        on_result=lambda seed, done, total: console.print(f"seed {seed} finished ({done}/{total})"),
        on_progress=lambda line: console.print(line, markup=False, soft_wrap=True),
        algorithm=algorithm,
        ledger=ledger or default_ledger(out),
        command=current_command(),
        reuse=reuse,
    )
    Console().print((out / "sweep.md").read_text())
    console.print(f"wrote {out / 'sweep.md'} and {out / 'results.json'} ({summary['seeds']} seeds)")


study_app = typer.Typer(no_args_is_help=True,
                        help="A reproduction's DTs where the network moved, without retraining.")
app.add_typer(study_app, name="study")


def _study(name: str, scenario: str, reproduction: Path, at: list[float] | None, preset: str, train_seed: int,
           algorithm: str, out: Path | None, device: str, set_: list[str] | None,
           adapted: list[Path] | None, ledger: Path | None) -> None:
    from hodt.reproduce.study import run_study

    get_scenario(scenario)
    if not reproduction.is_dir():
        raise UserError(f"--reproduction {reproduction}: no such folder; give a `hodt reproduce --out` one")
    config = load_config(preset, configuration.parse_assignments(set_ or []), scenario, algorithm)
    torch_device = resolve_device(device)
    out = out or reproduction / f"study-{name}"
    files.check_output_folder(out)
    files.lock_output(out)
    command = shlex.join(["hodt", *sys.argv[1:]]) if sys.argv[1:2] == ["study"] else f"hodt study {name}"
    summary = run_study(name, scenario, config, train_seed, reproduction, list(at or []), out, torch_device,
                        command, Console(stderr=True), adapted=list(adapted or []),
                        ledger=ledger or default_ledger(out))
    Console().print((out / "study.md").read_text(), markup=False)
    Console(stderr=True).print(f"wrote {out / 'study.md'} ({len(summary['conditions'])} conditions)")


Reproduction = Annotated[Path, typer.Option(help="the `hodt reproduce --out` folder whose DTs are studied")]
TrainSeed = Annotated[int, typer.Option(help="the reproduction's training seed")]
Rates = Annotated[list[float] | None, typer.Option(help="packets/s (default 0.6, 0.8 and 1.2 x the trained)")]
StudyOut = Annotated[Path | None, typer.Option(help="output folder (default REPRODUCTION/study-NAME)")]
AdaptedRuns = Annotated[list[Path] | None, typer.Option(
    "--adapted", help="a `hodt finetune --from PRETRAINED --set FIELD=VALUE` run of one of the "
    "reproduction's pretrained DTs, fine-tuned where the network moved: scored at its own condition "
    "(repeatable, one per chain)")]


@_command(study_app, name="scale")
def study_scale(
    scenario: ScenarioArg,
    reproduction: Reproduction,
    at: Annotated[list[int] | None, typer.Option(help="rings of the networks scored (default 3 4 6)")] = None,
    preset: Preset = "quick",
    train_seed: TrainSeed = 0,
    algorithm: Algorithm = "hodt",
    out: StudyOut = None,
    device: Device = "cpu",
    set_: Sets = None,
    adapted: AdaptedRuns = None,
    ledger: Ledger = None,
) -> None:
    """The DTs on larger networks (power.rings), beside the baselines, on test episodes."""
    _study("scale", scenario, reproduction, at, preset, train_seed, algorithm, out, device, set_, adapted,
           ledger)


@_command(study_app, name="load")
def study_load(
    scenario: ScenarioArg,
    reproduction: Reproduction,
    at: Rates = None,
    preset: Preset = "quick",
    train_seed: TrainSeed = 0,
    algorithm: Algorithm = "hodt",
    out: StudyOut = None,
    device: Device = "cpu",
    set_: Sets = None,
    adapted: AdaptedRuns = None,
    ledger: Ledger = None,
) -> None:
    """The DTs at other packet arrival rates, beside the baselines, on test episodes."""
    _study("load", scenario, reproduction, at, preset, train_seed, algorithm, out, device, set_, adapted,
           ledger)


@_command(study_app, name="channel")
def study_channel(
    scenario: ScenarioArg,
    reproduction: Reproduction,
    at: Annotated[list[str] | None, typer.Option(help="channels scored (default uma umi)")] = None,
    preset: Preset = "quick",
    train_seed: TrainSeed = 0,
    algorithm: Algorithm = "hodt",
    out: StudyOut = None,
    device: Device = "cpu",
    set_: Sets = None,
    adapted: AdaptedRuns = None,
    ledger: Ledger = None,
) -> None:
    """The DTs on 3GPP TR 38.901 UMa and UMi channels (power.channel), beside the baselines, on test
    episodes."""
    _study("channel", scenario, reproduction, at, preset, train_seed, algorithm, out, device, set_, adapted,
           ledger)


def _shown(value) -> str:
    """A value as ``--set`` takes it."""
    return str(value).lower() if isinstance(value, bool) else str(value)


@_command(config_app, name="show")
def config_show(
    scenario: Annotated[str | None, typer.Option(help="apply this scenario's defaults")] = None,
    preset: Preset = "quick",
    algorithm: Algorithm = "hodt",
    set_: Sets = None,
) -> None:
    """Every resolved config field, its value, and the layer that set it."""
    named = config_layers(preset, configuration.parse_assignments(set_ or []), scenario, algorithm)
    config, origin = configuration.resolve(named)
    rows = [(path, _shown(value), origin.get(path, "default"))
            for path, value in configuration.leaves(config)]
    widths = [max(len(row[i]) for row in rows) for i in range(2)]
    for path, value, layer in rows:
        print(f"{path:<{widths[0]}}  {value:<{widths[1]}}  {layer}")


_RESUMABLE = ("pretrain", "finetune")


def _command_name(argv: list[str]) -> str:
    return next((word for word in argv if not word.startswith("-")), "")


def _option(argv: list[str], flag: str) -> str | None:
    for index, word in enumerate(argv):
        if word == flag and index + 1 < len(argv):
            return argv[index + 1]
        if word.startswith(flag + "="):
            return word.split("=", 1)[1]
    return None


def continue_command(argv: list[str]) -> str:
    """The command that continues an interrupted ``hodt ARGV``: pretrain and finetune add
    ``--resume`` once they have a checkpoint; everything else runs again (reproduce and sweep
    reuse every finished stage)."""
    words = ["hodt", *argv]
    out = _option(argv, "--out")
    started = out is not None and (Path(out) / "checkpoint.pt").is_file()
    if _command_name(argv) in _RESUMABLE and started and "--resume" not in argv:
        words.append("--resume")
    return shlex.join(words)


def _rerun_hint(argv: list[str]) -> str:
    if _command_name(argv) in _RESUMABLE:
        return "continue with --resume"
    return "run the command again"


def _parser_message(error: typer.TyperException) -> str:
    format_message = getattr(error, "format_message", None)
    return " ".join((format_message() if format_message else str(error)).split())


class _Signalled:
    """The signal that ended the command, if one did (SIGTERM, SIGHUP or SIGINT)."""

    number: int | None = None


@contextmanager
def _signals_end_the_command():
    """SIGTERM, SIGHUP and SIGINT raise KeyboardInterrupt, so that a scheduler's or a shell's
    signal to this process alone ends the command as Ctrl-C does: the chain processes of
    ``reproduce`` with it, every stage resumable. SIGHUP stays ignored where it is (``nohup``)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(number, frame):
        _Signalled.number = number
        raise KeyboardInterrupt

    wanted = [signal.SIGTERM, signal.SIGINT, *([signal.SIGHUP] if hasattr(signal, "SIGHUP") else [])]
    previous = {number: signal.getsignal(number) for number in wanted}
    _Signalled.number = None
    for number in wanted:
        if not (number != signal.SIGINT and previous[number] == signal.SIG_IGN):
            signal.signal(number, interrupt)
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def _interrupted(argv: list[str]) -> int:
    resumes = _command_name(argv) in (*_RESUMABLE, "reproduce", "sweep", "study")
    verb = "resume" if resumes else "run again"
    number = _Signalled.number or signal.SIGINT
    what = "interrupted" if number == signal.SIGINT else f"stopped by {signal.Signals(number).name}"
    print(f"hodt: {what}; {verb} with {continue_command(argv)}", file=sys.stderr)
    return 128 + number


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] in (["reproduce"], ["sweep"], ["study"], ["rescore"]):
        source_commit()  # the ledger names the code that starts the run
    try:
        with _signals_end_the_command():
            return _main(argv)
    finally:
        files.release_outputs()


def _main(argv: list[str]) -> int:
    try:
        return app(args=argv, prog_name="hodt", standalone_mode=False) or 0
    except UserError as error:
        print(f"hodt: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"hodt: error: {files.describe_os_error(error, _rerun_hint(argv))}", file=sys.stderr)
        return 2
    except (_Interrupted, KeyboardInterrupt):  # the latter: a signal outside the command itself
        return _interrupted(argv)
    except typer.Abort:
        print("hodt: aborted", file=sys.stderr)
        return 130
    except typer.TyperException as error:  # bad flag or value, as reported by the parser
        message = _parser_message(error)
        if message:  # an empty message is the help page shown for a bare `hodt`
            print(f"hodt: error: {message}", file=sys.stderr)
        return 2


def entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entry()
