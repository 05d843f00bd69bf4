"""The generality claim, checked: a problem defined by its observation, action and reward alone
(examples/channel_selection.py) runs through hodt's unchanged pipeline."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from hodt import config as configuration
from hodt.data.dataset import collect, load, save
from hodt.evaluate.scoring import evaluate_model
from hodt.models.io import load_policy
from hodt.reproduce.pipeline import reproduce
from hodt.scenarios import SCENARIOS
from hodt.train.finetune import finetune
from hodt.train.pretrain import pretrain

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import channel_selection  # noqa: E402

CHANNEL = {"channel.links": 4, "channel.traffic.slots": 24}


@pytest.fixture
def channel_config(tiny_config):
    """The channel scenario's registered config, shrunk like every other scenario's in the tests."""
    config = channel_selection.register()
    for key, value in {**tiny_config.overrides, **CHANNEL}.items():
        config = configuration.override(config, key, value)
    configuration.validate(config)
    yield config
    del SCENARIOS["channel"]


@pytest.mark.slow
def test_collect_pretrain_finetune_evaluate(channel_config, tmp_path):
    scenario = SCENARIOS["channel"]
    save(collect(channel_config, scenario, "round_robin", 2, 0, "cpu"), tmp_path / "rr.h5")
    dataset = load(tmp_path / "rr.h5", "channel")
    assert dataset.num_actions == 4 and dataset.shape == (2, 24, 4)
    pretrain(channel_config, tmp_path / "rr.h5", tmp_path / "pt", "cpu")
    summary = finetune(channel_config, tmp_path / "ft", "cpu", pretrained=tmp_path / "pt")
    assert summary["scenario"] == "channel" and summary["final"]["delivered"] > 0
    model, state = load_policy(tmp_path / "ft" / "model.pt")
    again = evaluate_model(model, channel_config, "channel", state["target_return"], "cpu")
    assert again["mean_ms"] == pytest.approx(summary["final"]["mean_ms"])


def test_round_robin_never_collides_with_a_neighbor(channel_config):
    env = SCENARIOS["channel"].make_env(channel_config, "evaluation", 0, [0], "cpu")
    observation = env.reset()
    bands = channel_selection.RoundRobin(env).act(observation)[0]
    index, mask = env.neighbor_index[0], env.neighbor_mask[0]
    assert mask.any()
    assert (bands[index[mask]] != bands.repeat_interleave(mask.sum(1))).all()


@pytest.mark.slow
def test_a_reproduction_of_the_new_scenario_writes_its_report(channel_config, tmp_path):
    """The registry entry is all a scenario declares: `hodt reproduce` collects both datasets with the
    entry's policies, trains both chains and reports with no paper table and no claims."""
    config = channel_config
    for key, value in {"reproduce.dataset_episodes": 2, "reproduce.held_out_episodes": 2,
                       "reproduce.test_episodes": 2}.items():
        config = configuration.override(config, key, value)
    results = reproduce("channel", config, 0, tmp_path / "out", "cpu", show_progress=False,
                        ledger=tmp_path / "ledger.jsonl")
    report = (tmp_path / "out" / "report.md").read_text()
    assert results["claims"] == [] and set(results["test"]["methods"]) == {
        "random", "round_robin", "dt_pretrained_expert", "dt_finetuned_expert", "dt_pretrained_medium",
        "dt_finetuned_medium"}
    assert "| round robin (Expert) | local |" in report and "paper mean" not in report
    assert "declares no claims" in report and "## The sealed test set" in report
    assert len((tmp_path / "ledger.jsonl").read_text().splitlines()) == 1
