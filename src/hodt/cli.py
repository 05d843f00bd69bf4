"""The ``hodt`` command line. User mistakes end in one line on stderr and exit code 2."""

from __future__ import annotations

import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import torch
import typer
from rich.console import Console

from hodt import config as configuration
from hodt.errors import UserError
from hodt.scenarios import SCENARIOS

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Hybrid offline-online multi-agent decision transformers for wireless networks.",
)


class ScenarioName(StrEnum):
    power = "power"
    beam = "beam"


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


Preset = Annotated[str, typer.Option(help="configuration preset: paper or quick")]
Sets = Annotated[list[str] | None, typer.Option("--set", help="override a config field, FIELD=VALUE")]


@app.callback()
def _root() -> None:
    """hodt: simulators, baselines and decision-transformer training for wireless MARL."""


@app.command()
def baselines(
    scenario: Annotated[ScenarioName, typer.Argument(help="which network")],
    seed: Annotated[int | None, typer.Option(help="evaluation seed (default: the config's)")] = None,
    episodes: Annotated[int | None, typer.Option(help="evaluation episodes, batched")] = None,
    slots: Annotated[int | None, typer.Option(help="slots per episode")] = None,
    out: Annotated[Path | None, typer.Option(help="output folder")] = None,
    device: Annotated[str, typer.Option(help="cpu, cuda or cuda:N")] = "cpu",
    method: Annotated[list[str] | None, typer.Option(help="run only these methods (repeatable)")] = None,
    preset: Preset = "paper",
    set_: Sets = None,
) -> None:
    """Score every classical baseline on the common evaluation episode(s)."""
    from hodt.evaluate.baselines import print_table, run_baselines

    spec = SCENARIOS[scenario.value]
    overrides = configuration.parse_assignments(set_ or [])
    if seed is not None:
        overrides["evaluation.seed"] = seed
    if episodes is not None:
        overrides["evaluation.episodes"] = episodes
    if slots is not None:
        overrides[spec.slots_field] = slots
    config = configuration.load(preset, overrides, scenario.value)
    methods = method or list(spec.methods)
    unknown = [m for m in methods if m not in spec.methods]
    if unknown:
        raise UserError(
            f"unknown method {unknown[0]!r} for {spec.name}; expected one of {', '.join(spec.methods)}"
        )
    torch_device = resolve_device(device)
    console = Console(stderr=True)
    out = out or Path("results") / f"baselines-{spec.name}"
    summary = run_baselines(config, spec, methods, torch_device, out, console)
    print_table(summary, Console())
    console.print(f"wrote {out / 'baselines.json'} and the delay plot in {out}")


def _progress(console: Console):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
    )


@app.command()
def collect(
    scenario: Annotated[ScenarioName, typer.Argument(help="which network")],
    policy: Annotated[str, typer.Option(help="behavior policy: a method name of `hodt baselines`")],
    episodes: Annotated[int, typer.Option(help="episodes to record (batched)")],
    out: Annotated[Path, typer.Option(help="HDF5 file to write")],
    slots: Annotated[int | None, typer.Option(help="slots per episode")] = None,
    seed: Annotated[int, typer.Option(help="dataset seed (streams disjoint from evaluation)")] = 0,
    device: Annotated[str, typer.Option(help="cpu, cuda or cuda:N")] = "cpu",
    preset: Preset = "paper",
    set_: Sets = None,
) -> None:
    """Record an offline dataset: what each agent saw, did and received under a baseline."""
    from hodt.data.dataset import collect as collect_dataset
    from hodt.data.dataset import save

    spec = SCENARIOS[scenario.value]
    overrides = configuration.parse_assignments(set_ or [])
    if slots is not None:
        overrides[spec.slots_field] = slots
    if episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {episodes}")
    if seed < 0:
        raise UserError(f"--seed must be >= 0, got {seed}")
    config = configuration.load(preset, overrides, scenario.value)
    if policy not in spec.methods:
        expected = ", ".join(spec.methods)
        raise UserError(f"unknown policy {policy!r} for {spec.name}; expected one of {expected}")
    torch_device = resolve_device(device)
    console = Console(stderr=True)
    with _progress(console) as progress:
        task = progress.add_task(f"{policy} x {episodes}", total=getattr(config, spec.section).traffic.slots)
        dataset = collect_dataset(
            config,
            spec,
            policy,
            episodes,
            seed,
            torch_device,
            on_slot=lambda slot: progress.update(task, completed=slot),
        )
    save(dataset, out)
    returns = dataset.episode_returns
    console.print(
        f"wrote {out}: {episodes} episodes x {dataset.shape[1]} slots x {dataset.shape[2]} agents, "
        f"mean per-agent return {returns.mean():.4g}"
    )


@app.command()
def pretrain(
    dataset: Annotated[Path, typer.Option(help="HDF5 dataset from `hodt collect`")],
    out: Annotated[Path, typer.Option(help="run folder")],
    resume: Annotated[bool, typer.Option(help="continue the run in --out")] = False,
    device: Annotated[str, typer.Option(help="cpu, cuda or cuda:N")] = "cpu",
    preset: Preset = "paper",
    set_: Sets = None,
) -> None:
    """Offline pretraining of the decision transformer with cross-entropy."""
    from hodt.train.pretrain import pretrain as run_pretrain

    config = configuration.load(preset, configuration.parse_assignments(set_ or []))
    torch_device = resolve_device(device)
    summary = run_pretrain(config, dataset, out, torch_device, resume=resume)
    final = summary["final"]
    delay = final["eval_mean_delay_ms"]
    delay_text = "no packet delivered" if delay is None else f"{delay:.1f} ms"
    Console().print(
        f"pretrained on {summary['scenario']}/{summary['dataset_policy']}: eval mean delay "
        f"{delay_text}, return {final['eval_return']:.4g} "
        f"(dataset average {summary['dataset_average_return']:.4g}); "
        f"{summary['wall_seconds']:.0f} s; run in {out}"
    )


@app.command()
def finetune(
    out: Annotated[Path, typer.Option(help="run folder")],
    from_: Annotated[
        Path | None, typer.Option("--from", help="pretrained run folder (`hodt pretrain --out`)")
    ] = None,
    scratch: Annotated[
        ScenarioName | None, typer.Option(help="train online from a random init instead")
    ] = None,
    dataset: Annotated[
        Path | None, typer.Option(help="offline dataset for the anchors (default: the pretrained run's)")
    ] = None,
    resume: Annotated[bool, typer.Option(help="continue the run in --out")] = False,
    device: Annotated[str, typer.Option(help="cpu, cuda or cuda:N")] = "cpu",
    preset: Preset = "paper",
    set_: Sets = None,
) -> None:
    """Online fine-tuning with the hybrid loss and twin critics (or online training from scratch)."""
    from hodt.train.finetune import finetune as run_finetune

    if (from_ is None) == (scratch is None):
        raise UserError("give exactly one of --from PRETRAINED_RUN and --scratch SCENARIO")
    if from_ is not None and not (from_ / "model.pt").is_file():
        raise UserError(f"--from {from_}: no model.pt there; point it at a finished `hodt pretrain` run")
    from hodt.train import checkpoint

    scenario_name = scratch.value if scratch else checkpoint.load(from_ / "model.pt")["scenario"]
    config = configuration.load(preset, configuration.parse_assignments(set_ or []), scenario_name)
    torch_device = resolve_device(device)
    summary = run_finetune(
        config,
        out,
        torch_device,
        pretrained=from_,
        scratch_scenario=scratch.value if scratch else None,
        dataset_path=dataset,
        resume=resume,
    )
    final = summary["final"]
    delay = final["mean_ms"]
    delay_text = "no packet delivered" if delay is None else f"{delay:.1f} ms"
    Console().print(
        f"{summary['stage']} on {summary['scenario']}/{summary['dataset_policy']}: eval mean delay "
        f"{delay_text}, return {final['return']:.4g}; {summary['wall_seconds']:.0f} s; run in {out}"
    )


@app.command()
def evaluate(
    run: Annotated[Path, typer.Option(help="run folder holding model.pt")],
    out: Annotated[Path | None, typer.Option(help="output folder (default: the run folder)")] = None,
    seed: Annotated[int | None, typer.Option(help="evaluation seed (default: the run's)")] = None,
    episodes: Annotated[int | None, typer.Option(help="evaluation episodes")] = None,
    device: Annotated[str, typer.Option(help="cpu, cuda or cuda:N")] = "cpu",
) -> None:
    """Score a trained policy on the common evaluation episode, like `hodt baselines`."""
    import json

    from hodt.evaluate.baselines import print_table
    from hodt.files import write_json
    from hodt.train.pretrain import evaluate_model, load_policy

    model, state = load_policy(run / "model.pt")
    if (run / "checkpoint.pt").is_file() and not (run / "summary.json").is_file():
        Console(stderr=True).print(
            f"note: {run} has not finished; its model.pt is the policy kept at its last checkpoint",
            soft_wrap=True,
        )
    config = configuration.from_dict(configuration.Config, json.loads(state["config"]))
    if seed is not None:
        config = configuration.override(config, "evaluation.seed", seed)
    if episodes is not None:
        config = configuration.override(config, "evaluation.episodes", episodes)
    configuration.validate(config)
    torch_device = resolve_device(device)
    result = evaluate_model(
        model.to(torch_device), config, state["scenario"], state["target_return"], torch_device
    )
    spec = SCENARIOS[state["scenario"]]
    name = f"dt_{state.get('stage', 'pretrained')}_{state['dataset_policy']}"
    stats = {key: result[key] for key in ("mean_ms", "p90_ms", "p99_ms", "delivered", "undelivered")}
    summary = {
        "scenario": spec.name,
        "seed": config.evaluation.seed,
        "episodes": config.evaluation.episodes,
        "slots": getattr(config, spec.section).traffic.slots,
        "methods": {name: stats},
        "return": result["return"],
    }
    out = out or run
    write_json(summary, out / "evaluation.json")
    print_table(summary, Console())
    Console(stderr=True).print(f"wrote {out / 'evaluation.json'}")


@app.command()
def reproduce(
    scenario: Annotated[ScenarioName, typer.Argument(help="which network")],
    preset: Annotated[
        str, typer.Option(help="configuration preset: quick (minutes) or paper (hours)")
    ] = "quick",
    seed: Annotated[int, typer.Option(help="training seed: datasets, initialization, exploration")] = 0,
    out: Annotated[Path | None, typer.Option(help="output folder (default results/reproduce-...)")] = None,
    device: Annotated[str, typer.Option(help="cpu, cuda or cuda:N")] = "cpu",
    only: Annotated[
        str | None,
        typer.Option(
            help="run only the expert or the medium chain (collect, pretrain, fine-tune), no report: "
            "two such processes fill one --out in parallel; a last call without --only writes the report"
        ),
    ] = None,
    set_: Sets = None,
) -> None:
    """The whole pipeline: baselines, datasets, pretraining, fine-tuning, evaluation, report."""
    from hodt.report.claims import percent
    from hodt.reproduce.pipeline import reproduce as run_reproduce

    if seed < 0:
        raise UserError(f"--seed must be >= 0, got {seed}")
    config = configuration.load(preset, configuration.parse_assignments(set_ or []), scenario.value)
    torch_device = resolve_device(device)
    out = out or Path("results") / f"reproduce-{scenario.value}-{preset}-seed{seed}"
    results = run_reproduce(scenario.value, config, seed, out, torch_device, preset=preset, only=only)
    if only is not None:
        Console(stderr=True).print(f"{only} chain done in {out}: {results['wall_seconds']}", markup=False)
        return
    from hodt.evaluate.baselines import print_table

    section = getattr(config, SCENARIOS[scenario.value].section)
    print_table(
        {
            "scenario": scenario.value,
            "seed": config.evaluation.seed,
            "episodes": config.evaluation.episodes,
            "slots": section.traffic.slots,
            "methods": results["methods"],
        },
        Console(),
    )
    for claim in results["claims"]:
        mark = "yes" if claim["holds"] else "no "
        held_out = ""
        if "held_out" in claim:
            there = "holds" if claim["held_out_holds"] else "fails"
            held_out = f"; held-out episodes {percent(claim['held_out'])}, {there}"
        Console().print(
            f"[{mark}] {claim['text']}: {percent(claim['ours'])} (paper {percent(claim['paper'])}){held_out}",
            markup=False,
        )
    Console(stderr=True).print(f"wrote {out / 'report.md'} and {out / 'results.json'}")


@app.command()
def sweep(
    scenario: Annotated[ScenarioName, typer.Argument(help="which network")],
    seeds: Annotated[int, typer.Option(help="independent reproductions (training seeds 0..N-1)")] = 3,
    preset: Annotated[str, typer.Option(help="configuration preset: quick or paper")] = "quick",
    address: Annotated[
        str | None, typer.Option(help="an existing Ray cluster (default: a local Ray)")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="output folder (default results/sweep-...)")] = None,
    device: Annotated[str, typer.Option(help="cpu, cuda or cuda:N (on every worker)")] = "cpu",
    set_: Sets = None,
) -> None:
    """Many reproductions as Ray tasks; every number as mean ± 95% interval over seeds."""
    from hodt.reproduce.sweep import sweep as run_sweep

    overrides = configuration.parse_assignments(set_ or [])
    resolve_device(device)
    out = out or Path("results") / f"sweep-{scenario.value}-{preset}"
    console = Console(stderr=True)
    summary = run_sweep(
        scenario.value,
        seeds,
        preset,
        overrides,
        out,
        device,
        address,
        on_result=lambda seed, done, total: console.print(f"seed {seed} finished ({done}/{total})"),
    )
    Console().print((out / "sweep.md").read_text())
    console.print(f"wrote {out / 'sweep.md'} and {out / 'sweep.json'} ({summary['seeds']} seeds)")


def main(argv: list[str] | None = None) -> int:
    try:
        return app(args=argv, prog_name="hodt", standalone_mode=False) or 0
    except UserError as error:
        print(f"hodt: error: {error}", file=sys.stderr)
        return 2
    except typer.Abort:
        print("hodt: aborted", file=sys.stderr)
        return 130
    except typer.TyperException as error:  # bad flag or value, as reported by the parser
        format_message = getattr(error, "format_message", None)
        message = " ".join((format_message() if format_message else str(error)).split())
        if message:  # an empty message is the help page shown for a bare `hodt`
            print(f"hodt: error: {message}", file=sys.stderr)
        return 2


def entry() -> None:
    sys.exit(main())
