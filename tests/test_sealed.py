"""The sealed test episodes open only inside a ledgered scoring; everything else gets one line, exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from hodt.envs.seeding import RETIRED_TEST_SEEDS, generators, sealed_test_scoring
from hodt.errors import UserError
from hodt.evaluate import ledger
from hodt.scenarios import SCENARIOS, load_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("seed", [1, 2, 123])
def test_sealed_test_seeds_refuse_outside_a_scoring(seed):
    with pytest.raises(UserError, match="sealed"):
        generators("test", seed, [0], "layout")
    with pytest.raises(UserError, match="sealed"):  # a full key inside a mixed batch too
        generators("evaluation", 4, [("test", seed, 3)], "fading")
    with sealed_test_scoring():
        inside = generators("test", seed, [0], "layout")[0].initial_seed()
    assert generators("test", 0, [0], "layout")[0].initial_seed() != inside


def test_the_retired_test_seed_is_development():
    assert RETIRED_TEST_SEEDS == {0}
    assert load_config("paper", {}, "power").reproduce.test_seed not in RETIRED_TEST_SEEDS
    generators("test", 0, [0, 15], "arrivals")  # no error


def test_scoring_test_writes_its_line_before_the_episodes_open(tmp_path):
    path = tmp_path / "ledger.jsonl"
    with ledger.scoring_test(path, scenario="power", key="k", seed=1, episodes=2, methods=["itlinq"],
                             what="a test", command="hodt test") as line:
        assert ledger.read(path) == [line]  # on record while the scoring runs
        generators("test", 1, [0], "layout")
    assert line["command"] == "hodt test" and line["seed"] == 1 and "date" in line and "commit" in line
    with pytest.raises(UserError):
        generators("test", 1, [0], "layout")  # closed again after it


def test_a_research_script_asking_for_sealed_episodes_exits_2_with_one_line():
    script = ROOT / "research" / "held_out_episodes.py"
    run = subprocess.run([sys.executable, str(script), "--run", "a=/nonexistent", "--purpose", "test",
                          "--seed", "1"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "sealed" in lines[0] and "Traceback" not in run.stderr


def test_every_research_script_reports_user_errors_as_one_line():
    for script in sorted((ROOT / "research").glob("*.py")):
        assert "sys.exit(run_script(main))" in script.read_text(), script.name


def test_an_environment_cannot_be_built_on_sealed_episodes():
    config = load_config("quick", {}, "power")
    with pytest.raises(UserError, match="sealed"):
        SCENARIOS["power"].make_env(config, "test", config.reproduce.test_seed, range(1), torch.device("cpu"))


def test_the_ledger_names_the_commit_the_process_started_from(monkeypatch, tmp_path):
    """A commit made while a long run works is not the code that ran: the commit is read once."""
    ledger.source_commit.cache_clear()
    heads = iter(["a" * 40, "b" * 40])

    def git(argv, **kwargs):
        out = next(heads) if argv[1] == "rev-parse" else ""
        return subprocess.CompletedProcess(argv, 0, stdout=out, stderr="")

    monkeypatch.setattr(ledger.subprocess, "run", git)
    try:
        assert ledger.source_commit() == "a" * 40
        line = ledger.append(tmp_path / "ledger.jsonl", {"what": "a test"})
        assert line["commit"] == "a" * 40
    finally:
        ledger.source_commit.cache_clear()
