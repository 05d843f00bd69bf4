"""``--algorithm paper`` is the paper's fine-tuning: every addition of hodt off, nothing else."""

from __future__ import annotations

import dataclasses

import pytest

from hodt.cli import main
from hodt.config import ALGORITHMS, online_episodes
from hodt.errors import UserError
from hodt.scenarios import load_config
from hodt.train.finetune import finetune


@pytest.mark.parametrize("scenario", ["power", "beam"])
def test_paper_switches_off_every_addition_and_keeps_the_rest(scenario):
    hodt = load_config("paper", scenario=scenario)
    paper = load_config("paper", scenario=scenario, algorithm="paper")
    f = paper.finetune
    assert (f.critic_reward, f.critic_reward_scope, f.lambda_kl) == ("linear", "own", 0.0)
    assert not f.select_on_validation and f.validation_episodes == 0 and f.imitate_exploration
    assert f.lambda_rl == hodt.finetune.lambda_rl  # the paper's own term, at the scenario's weight
    changed = {k for k, v in dataclasses.asdict(f).items() if v != getattr(hodt.finetune, k)}
    # and the iterations, so that the same budget is all exploratory
    assert changed <= {path.removeprefix("finetune.") for path in ALGORITHMS["paper"]} | {"iterations"}
    assert f.iterations == online_episodes(hodt.finetune)["total"] == 200
    assert dataclasses.replace(paper, finetune=hodt.finetune) == hodt  # only fine-tuning: the same starts


def test_set_comes_after_the_algorithm_and_an_unknown_one_is_refused():
    config = load_config("quick", {"finetune.lambda_kl": 0.5}, "power", "paper")
    assert config.finetune.lambda_kl == 0.5
    assert load_config("quick", scenario="power", algorithm="hodt") == load_config("quick", scenario="power")
    with pytest.raises(UserError, match="unknown algorithm"):
        load_config("quick", scenario="power", algorithm="nope")


def test_config_show_names_the_algorithm_layer(capsys):
    assert main(["config", "show", "--scenario", "power", "--algorithm", "paper"]) == 0
    lines = {line.split()[0]: line.split()[2:] for line in capsys.readouterr().out.splitlines()}
    assert lines["finetune.lambda_kl"] == ["algorithm", "paper"]
    assert lines["finetune.lambda_rl"] == ["scenario", "power"]


def test_the_paper_algorithm_keeps_the_last_policy_within_the_paper_budget(tmp_path, tiny_config):
    overrides = {**tiny_config.overrides, "finetune.iterations": 2}
    config = load_config("quick", overrides, "power", "paper")
    summary = finetune(config, tmp_path / "run", "cpu", scratch_scenario="power")
    assert summary["model"] == "last" and summary["final"] == summary["last"]
    # one exploratory episode per iteration (and the scaler's first episode from scratch), nothing else
    assert summary["online_episodes"] == {"exploratory": 3, "validation": 0, "total": 3}
