"""The committed paper-preset reports ship the policies they scored, and those policies score the
committed numbers again without training."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hodt.checkpoint import cpu_capability
from hodt.evaluate.scoring import score_run
from hodt.files import file_sha256
from hodt.reproduce.rescore import protocol_config

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
SHIPPED = sorted(path.parent for path in RESULTS.rglob("results.json")
                 if "policies" in json.loads(path.read_text()))


def test_the_power_reproduction_ships_its_policies():
    assert RESULTS / "reproduce-power-paper" in SHIPPED


@pytest.mark.parametrize("report", SHIPPED, ids=lambda path: path.name)
def test_every_shipped_policy_is_the_one_scored(report):
    saved = json.loads((report / "results.json").read_text())
    for name, entry in saved["policies"].items():
        folder = report / entry["folder"]
        assert file_sha256(folder / "model.pt") == entry["model_sha256"], name
        assert (folder / "config.json").is_file(), name


def test_a_shipped_policy_scores_its_committed_number_on_the_common_episode():
    """Bit for bit on the CPU kernels the report was made on; within 5% on others, where float32
    kernels may flip a few decisions."""
    report = RESULTS / "reproduce-power-paper"
    saved = json.loads((report / "results.json").read_text())
    config = protocol_config(saved)
    entry = saved["policies"]["dt_finetuned_medium"]
    scored = score_run(report / entry["folder"] / "model.pt", config, config.evaluation.seed,
                       config.evaluation.episodes, "cpu")
    committed = saved["methods"]["dt_finetuned_medium"]
    if saved["cpu_capability"] == cpu_capability():
        assert scored["mean_ms"] == committed["mean_ms"]
        assert scored["undelivered"] == committed["undelivered"]
    else:
        assert scored["mean_ms"] == pytest.approx(committed["mean_ms"], rel=0.05)


def test_a_policy_saved_with_a_retired_field_loads_at_the_kept_value_and_is_refused_at_another(tmp_path):
    """The shipped policies record ``action_head=flat``, which hodt no longer has: they load; a
    policy that used the retired factorized head is refused in one line naming the commit."""
    from hodt import checkpoint
    from hodt.errors import UserError
    from hodt.models.io import load_policy

    path = RESULTS / "reproduce-power-paper" / "policies" / "dt_pretrained_medium" / "model.pt"
    state = checkpoint.load(path)
    assert state["model_config"]["action_head"] == "flat"
    model, _ = load_policy(path)
    assert not hasattr(model.config, "action_head")
    state["model_config"]["action_head"] = "factorized"
    checkpoint.save(state, tmp_path / "model.pt")
    with pytest.raises(UserError, match="model.action_head=factorized is retired .* commit 86abdd1"):
        load_policy(tmp_path / "model.pt")
