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
    config = configuration.load(preset, overrides)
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
