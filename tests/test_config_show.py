"""``hodt config show``, the scenario layer, strict claims and the sweep's task resources."""

from __future__ import annotations

import pytest

from hodt import config as configuration
from hodt.cli import main
from hodt.errors import UserError
from hodt.reproduce.sweep import task_options
from hodt.scenarios import SCENARIOS, Claim, load_config


def shown(capsys, *args) -> dict[str, tuple[str, str]]:
    assert main(["config", "show", *args]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()]
    return {row[0]: (row[1], " ".join(row[2:])) for row in rows}


def test_every_field_with_the_layer_that_set_it(capsys):
    rows = shown(capsys, "--scenario", "power", "--set", "finetune.iterations=7")
    assert rows["finetune.iterations"] == ("7", "--set")
    assert rows["finetune.lambda_rl"] == ("6.0", "scenario power")
    assert rows["model.d_model"] == ("64", "preset quick")
    assert rows["finetune.twin_critics"] == ("true", "default")
    assert set(rows) == {path for path, _ in configuration.leaves(configuration.Config())}


def test_without_a_scenario_nothing_comes_from_one(capsys):
    rows = shown(capsys, "--preset", "paper")
    assert rows["finetune.lambda_rl"] == ("1.0", "default")
    assert not any(layer.startswith(("scenario", "preset")) for _, layer in rows.values())


def test_the_registry_holds_the_scenario_defaults():
    assert SCENARIOS["beam"].defaults["finetune.lambda_rl"] == 5.0
    assert load_config("quick", scenario="beam").finetune.validation_episodes == 8
    assert configuration.load("quick").finetune.validation_episodes == 2  # scenario-free use
    assert configuration.load("quick", scenario_defaults=SCENARIOS["beam"].layer("quick")) == \
        load_config("quick", scenario="beam")
    # the scenario layer also names its datasets, per preset
    assert load_config("quick", scenario="beam").reproduce.dataset_episodes == 4
    assert load_config("paper", scenario="power").reproduce.expert_policy == "wmmse"


def test_below_is_strict():
    below = next(c for c in SCENARIOS["power"].claims if c.text.startswith("fine-tuned (Medium) below"))
    means = {"dt_finetuned_medium": 40.0, "dt_pretrained_medium": 40.0}
    assert below.relative(means) == 0.0 and not below.holds(below.relative(means))
    assert below.holds(below.relative({**means, "dt_finetuned_medium": 39.9}))
    within = Claim("within 3%", "a", "b", "<=", 0.03)
    assert within.holds(0.03)


@pytest.mark.parametrize("device,gpus", [("cpu", 0), ("cuda", 1), ("cuda:1", 1)])
def test_sweep_tasks_request_a_gpu_on_cuda(device, gpus):
    assert task_options(device) == {"num_cpus": 1, "num_gpus": gpus}


def test_integers_are_read_exactly_never_through_a_float():
    config = configuration.load()
    exact = 9007199254740993  # 2^53 + 1: a float rounds it to ...992
    assert configuration.override(config, "pretrain.seed", str(exact)).pretrain.seed == exact
    assert configuration.override(config, "pretrain.epochs", "1e1").pretrain.epochs == 10
    for bad in ("1.5", "9007199254740993.0", "1e300", "true", "x"):
        with pytest.raises(UserError, match="pretrain.epochs"):
            configuration.override(config, "pretrain.epochs", bad)
    with pytest.raises(UserError, match="pretrain.seed"):  # above what the generators take
        configuration.validate(configuration.override(config, "pretrain.seed", str(2**63)))
