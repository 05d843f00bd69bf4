"""The ``hodt`` command line: user mistakes and a tiny successful baselines run."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hodt.baselines.power import POWER_METHODS
from hodt.cli import main

TINY = ["--slots", "5", "--set", "power.rings=1"]


@pytest.mark.parametrize(
    "args,needle",
    [
        (["baselines", "power", "--set", "power.traffic.arrival_rate_pps=-1"], "arrival_rate_pps"),
        (["baselines", "nope"], "nope"),
        (["baselines", "power", "--method", "nope"], "nope"),
        (["baselines", "power", "--slots", "0"], "slots"),
        (["baselines", "power", "--device", "foo"], "foo"),
        (["baselines", "power", "--device", "cuda:99"], "cuda:99"),
        (["baselines", "power", "--set", "power.bogus=1"], "bogus"),
        (["baselines", "power", "--set", "power.rings"], "FIELD=VALUE"),
        (["baselines", "power", "--set", "power.rings=1.5"], "power.rings"),
        (["baselines", "power", "--set", "power.rings=inf"], "power.rings"),
        (["baselines", "power", "--slots", "x"], "--slots"),
        (["baselines", "power", "--preset", "huge"], "huge"),
        (["baselines", "power", "--eval-seed", "-1"], "seed"),
        (["nosuchcommand"], "nosuchcommand"),
    ],
)
def test_user_mistakes_exit_2_with_one_line(args, needle, capsys, tmp_path):
    out = tmp_path / "out"
    code = main([*args, "--out", str(out)] if args[0] == "baselines" and len(args) > 1 else args)
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("hodt: error: ")
    assert needle in lines[0]
    assert "Traceback" not in captured.err
    assert captured.out == ""
    assert not out.exists()  # no partial output


@pytest.mark.slow  # a fresh interpreter imports torch
def test_real_exit_code_and_stderr():
    """Through the console-script entry point in a fresh interpreter."""
    code = "import sys; from hodt.cli import entry; sys.argv = ['hodt', *sys.argv[1:]]; entry()"
    result = subprocess.run(
        [sys.executable, "-c", code, "baselines", "power", "--set", "power.traffic.arrival_rate_pps=-1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("hodt: error: ")
    assert "arrival_rate_pps" in result.stderr
    assert result.stdout == ""


def test_tiny_baselines_run(capsys, tmp_path):
    code = main(["baselines", "power", *TINY, "--out", str(tmp_path)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads((tmp_path / "baselines.json").read_text())
    assert summary["scenario"] == "power"
    assert summary["seed"] == 4 and summary["episodes"] == 1 and summary["slots"] == 5
    assert list(summary["methods"]) == list(POWER_METHODS)
    assert len(POWER_METHODS) == 7
    totals = set()
    for name, row in summary["methods"].items():
        for key in ("mean_ms", "p90_ms", "p99_ms", "delivered", "undelivered"):
            assert key in row, (name, key)
        assert isinstance(row["delivered"], int) and isinstance(row["undelivered"], int)
        if row["delivered"]:
            assert 0 < row["mean_ms"] and row["p90_ms"] <= row["p99_ms"] <= 5 * 20.0
        totals.add(row["delivered"] + row["undelivered"])
    assert len(totals) == 1  # every method saw the same packets
    assert any(row["delivered"] > 0 for row in summary["methods"].values())
    pngs = list(tmp_path.glob("*.png"))
    assert pngs and pngs[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob("*.tmp*"))  # atomic writes left no temporary files
    for name in POWER_METHODS:
        assert name in captured.out  # the table


def test_method_selection_and_seed(tmp_path):
    out = tmp_path / "run"
    assert (
        main(
            [
                "baselines",
                "power",
                *TINY,
                "--method",
                "full_power",
                "--method",
                "itlinq",
                "--eval-seed",
                "7",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    summary = json.loads((out / "baselines.json").read_text())
    assert list(summary["methods"]) == ["full_power", "itlinq"]
    assert summary["seed"] == 7


@pytest.mark.filterwarnings("ignore:No artists with labels")
def test_baselines_json_is_strict_json_when_nothing_is_delivered(tmp_path):
    args = [
        "baselines",
        "power",
        *TINY,
        "--set",
        "power.traffic.arrival_rate_pps=0",
        "--method",
        "full_power",
    ]
    assert main([*args, "--out", str(tmp_path)]) == 0

    def reject(token):
        raise ValueError(f"non-JSON constant {token}")

    json.loads((tmp_path / "baselines.json").read_text(), parse_constant=reject)


@pytest.mark.parametrize("width", [20, 40, 200])
def test_the_delay_table_keeps_every_number_at_any_terminal_width(width):
    from rich.console import Console

    from hodt.evaluate.baselines import print_table

    methods = {name: {"mean_ms": 10.0 + i, "p90_ms": 20.0 + i, "p99_ms": 30.0 + i,
                      "delivered_mean_ms": 9.5 + i, "delivered": 100 + i, "undelivered": i}
               for i, name in enumerate(POWER_METHODS)}
    console = Console(width=width, record=True)
    print_table({"scenario": "power", "seed": 4, "episodes": 1, "slots": 5, "methods": methods}, console)
    text = console.export_text()
    shown = " ".join(text.split())
    for i, name in enumerate(POWER_METHODS):
        assert name in shown and f"{10.0 + i:.1f}" in shown and f"{9.5 + i:.1f}" in shown, (width, name)
    assert ("┃" in text) == (width == 200)  # a table only where one fits
