"""Learning when to transmit: the weighted imitation loss, hierarchical decoding and the imitation
measures, each against a hand computation on a toy input."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch
import torch.nn.functional as F

from hodt.cli import main
from hodt.data.dataset import collect, save
from hodt.evaluate.imitation import imitation_metrics
from hodt.models.decision_transformer import DecisionTransformer, DTConfig
from hodt.models.dt_policy import decide
from hodt.scenarios import SCENARIOS
from hodt.train.losses import imitation_loss
from hodt.train.pretrain import Pretrainer, WindowSampler, build_model, dataset_imitation
from scripts import run_as_main


def tiny(num_actions: int = 7, n_layer: int = 2, std: float = 0.3) -> DecisionTransformer:
    """A tiny DT, every weight re-drawn with spread ``std`` so that outputs depend on the inputs."""
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(num_actions=num_actions, own_features=3, shared_features=2,
                                         max_neighbors=3, context=4, max_slots=40, d_model=16,
                                         n_layer=n_layer, n_head=2, dropout=0.0))
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for parameter in model.parameters():
            if parameter.ndim >= 2 and std:
                parameter.copy_(torch.randn(parameter.shape, generator=generator) * std)
    return model.eval()


def inputs(model: DecisionTransformer, batch: int, slots: int, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    c = model.config
    return (torch.randn(batch, slots, generator=generator),
            torch.randn(batch, slots, c.x_dim, generator=generator),
            torch.randint(c.num_actions, (batch, slots), generator=generator),
            torch.arange(slots).expand(batch, -1))


def head_scores(model: DecisionTransformer, *batch) -> tuple[torch.Tensor, torch.Tensor]:
    """The model's output and what its linear head computed on the way."""
    seen = []
    handle = model.head.register_forward_hook(lambda module, args, out: seen.append(out))
    with torch.no_grad():
        out = model(*batch)
    handle.remove()
    return out, seen[0]


# --- the head ------------------------------------------------------------------------------------


def test_the_head_returns_the_linear_head_unchanged():
    model = tiny()
    logits, scores = head_scores(model, *inputs(model, 3, 4))
    assert torch.equal(logits, scores)
    assert not torch.allclose(logits.logsumexp(-1), torch.zeros(3, 4), atol=1e-3)  # not normalized


# --- the weighted loss --------------------------------------------------------------------------------


def test_masked_loss_is_the_mean_over_kept_slots_by_hand():
    logits = torch.tensor([[[2.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [[0.0, 0.0, 3.0], [1.0, 1.0, 1.0]]],
                          requires_grad=True)
    actions = torch.tensor([[0, 2], [1, 1]])
    keep = torch.tensor([[True, False], [True, False]])
    # -log softmax: slot (0, 0) picks 2 of (2, 0, 0); slot (1, 0) picks 0 of (0, 0, 3)
    by_hand = (-(2 - math.log(math.exp(2) + 2)) - (0 - math.log(2 + math.exp(3)))) / 2
    loss = imitation_loss(logits, actions, keep)
    assert loss.item() == pytest.approx(by_hand, rel=1e-6)
    loss.backward()
    assert torch.all(logits.grad[~keep] == 0) and torch.all(logits.grad[keep].abs().sum(-1) > 0)
    # no mask: exactly the cross-entropy over every slot
    plain = F.cross_entropy(logits.reshape(-1, 3), actions.reshape(-1))
    assert torch.equal(imitation_loss(logits, actions), plain)
    assert imitation_loss(logits, actions, torch.zeros_like(keep)).item() == 0.0


@pytest.fixture(scope="module")
def power_data(tiny_config):
    config = tiny_config()
    return config, collect(config, SCENARIOS["power"], "wmmse", 2, 0, "cpu")


def test_sampler_marks_empty_queues(power_data):
    config, dataset = power_data
    queued = dataset.queued()
    backlog = dataset.own[..., list(dataset.own_features).index("backlog_bits")]
    assert queued.dtype == bool and (queued == (backlog > 0)).all()
    assert 0 < queued.mean() < 1  # both kinds of slot occur
    sampler = WindowSampler(build_model(config, dataset), dataset, "cpu")
    N, T, K = dataset.shape
    assert torch.equal(sampler.queued, torch.from_numpy(queued).permute(0, 2, 1).reshape(N * K, T))


def test_backlog_weighted_loss_by_hand():
    logits = torch.tensor([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 3.0]])
    actions = torch.tensor([0, 2, 1])
    backlog = torch.tensor([3e5, 0.0, 1e5])  # bits; the empty queue carries no loss
    nll = [-(2 - math.log(math.exp(2) + 2)), None, -(0 - math.log(2 + math.exp(3)))]
    by_hand = (3 * nll[0] + 1 * nll[2]) / 4
    assert imitation_loss(logits, actions, backlog).item() == pytest.approx(by_hand, rel=1e-6)


def test_backlog_weighting_weighs_each_sampled_slot_by_its_backlog(power_data, tiny_config):
    config, dataset = power_data
    weighted = tiny_config(**{"pretrain.loss_weighting": "backlog"})
    trainer = Pretrainer(build_model(weighted, dataset), weighted)
    sampler = WindowSampler(trainer.model, dataset, "cpu")
    state = trainer.generator.get_state()
    returns, x, actions, targets, slots, backlog = sampler.sample(weighted.pretrain.batch_size,
                                                                  trainer.generator)
    trainer.generator.set_state(state)
    queued = backlog > 0
    assert queued.any() and backlog.max() > backlog[queued].min()  # weights differ
    with torch.no_grad():
        logits = trainer.model(returns, x, actions, slots)
    nll = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets.reshape(-1), reduction="none")
    by_hand = float((nll * backlog.reshape(-1)).sum() / backlog.sum())
    loss = trainer.step(sampler)
    assert loss == pytest.approx(by_hand, rel=1e-5)
    masked = float(imitation_loss(logits, targets, queued))
    assert abs(by_hand - masked) > 10 * 1e-5 * by_hand  # the check tells the two weightings apart


def test_backlog_weighting_without_a_backlog_exits_2(power_data, tiny_config, tmp_path, capsys):
    _, dataset = power_data
    features = tuple("queue" if name == "backlog_bits" else name for name in dataset.own_features)
    save(dataclasses.replace(dataset, own_features=features), tmp_path / "no_backlog.h5")
    code = main(["pretrain", "--dataset", str(tmp_path / "no_backlog.h5"), "--out", str(tmp_path / "run"),
                 *tiny_config.sets(), "--set", "pretrain.loss_weighting=backlog"])
    assert code == 2 and "records no backlog_bits" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_perturbed_teachers_labels_are_imitated_with_the_played_actions_in_the_context(tiny_config):
    config = tiny_config()
    dataset = collect(config, SCENARIOS["power"], "wmmse", 2, 0, "cpu", action_noise=0.5)
    trainer = Pretrainer(build_model(config, dataset), config)
    sampler = WindowSampler(trainer.model, dataset, "cpu")
    N, T, K = dataset.shape
    labels = torch.from_numpy(dataset.labels.astype("int64")).permute(0, 2, 1).reshape(N * K, T)
    assert torch.equal(sampler.targets, labels)
    state = trainer.generator.get_state()
    returns, x, actions, targets, slots, *_ = sampler.sample(config.pretrain.batch_size, trainer.generator)
    trainer.generator.set_state(state)
    assert not torch.equal(actions, targets)
    with torch.no_grad():
        logits = trainer.model(returns, x, actions, slots)
    loss = trainer.step(sampler)
    assert loss == pytest.approx(float(imitation_loss(logits, targets)), rel=1e-6)
    assert loss != pytest.approx(float(imitation_loss(logits, actions)), rel=1e-3)


# --- decoding ----------------------------------------------------------------------------------------


def test_hierarchical_decoding_by_hand():
    probabilities = torch.tensor([
        [0.40, 0.35, 0.25],  # joint argmax silent; P(silent) < 0.5: transmit, action 1
        [0.60, 0.10, 0.30],  # silent either way at tau 0.5
        [0.20, 0.30, 0.50],  # action 2 either way
        [0.45, 0.10, 0.45],  # a tie in the joint; hierarchical: transmit, action 2
    ])
    logits = probabilities.log()
    assert decide(logits).tolist() == [0, 0, 2, 0]
    assert decide(logits, "hierarchical", 0.5).tolist() == [1, 0, 2, 2]
    assert decide(logits, "hierarchical", 0.3).tolist() == [0, 0, 2, 0]
    assert decide(logits, "hierarchical", 0.65).tolist() == [1, 2, 2, 2]
    assert decide(logits, "hierarchical", 0.0).tolist() == [0, 0, 0, 0]
    assert decide(logits[None], "hierarchical", 0.5).shape == (1, 4)


# --- the measures --------------------------------------------------------------------------------------


def test_imitation_metrics_by_hand():
    teacher = torch.tensor([0, 3, 6, 0, 2, 5, 1, 0])
    predicted = torch.tensor([0, 0, 6, 4, 5, 5, 3, 2])
    queued = torch.tensor([True] * 7 + [False])  # the last slot's disagreement does not count
    m = imitation_metrics(predicted, teacher, queued)
    assert m["queued_slots"] == 7
    assert m["accuracy"] == pytest.approx(3 / 8)
    assert m["queued_accuracy"] == pytest.approx(3 / 7)
    assert m["silent_when_teacher_transmits"] == pytest.approx(1 / 7)  # 3 -> 0
    assert m["transmit_when_teacher_silent"] == pytest.approx(1 / 7)  # 0 -> 4
    assert m["level_errors"] == pytest.approx(2 / 7)  # 2 -> 5 and 1 -> 3
    assert m["level_error_distance"] == pytest.approx(2.5)
    none_queued = imitation_metrics(predicted, teacher, torch.zeros(8, dtype=torch.bool))
    assert none_queued["queued_accuracy"] is None and none_queued["queued_slots"] == 0
    exact = imitation_metrics(teacher, teacher, queued)
    assert exact["queued_accuracy"] == 1.0 and exact["level_error_distance"] is None


def test_dataset_imitation_covers_the_first_episodes_in_context_blocks(power_data):
    config, dataset = power_data
    model = build_model(config, dataset)
    sampler = WindowSampler(model, dataset, "cpu")
    N, T, K = dataset.shape
    blocks = list(sampler.blocks(1))
    assert sum(block[4].shape[1] for block in blocks) == T
    assert all(block[4].shape[0] == K and block[4][0, 0] % config.model.context == 0 for block in blocks)
    model.train()
    m = dataset_imitation(model, sampler, config)
    assert model.training
    assert m["queued_slots"] == int(dataset.queued()[0].sum())
    total = m["queued_accuracy"] + m["silent_when_teacher_transmits"] + m["transmit_when_teacher_silent"]
    assert total + m["level_errors"] == pytest.approx(1.0)


@pytest.fixture(scope="module")
def pretrained_run(power_data, tmp_path_factory, tiny_config):
    """A tiny power pretraining through the CLI."""
    _, dataset = power_data
    folder = tmp_path_factory.mktemp("pretrained")
    save(dataset, folder / "pa.h5")
    assert main(["pretrain", "--dataset", str(folder / "pa.h5"), "--out", str(folder / "run"),
                 *tiny_config.sets()]) == 0
    return folder / "run"


def test_cli_pretrain_then_hierarchical_evaluate(pretrained_run, tmp_path, capsys):
    run = pretrained_run
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert all(0 <= row["imitation_queued_accuracy"] <= 1 for row in rows)
    delivered = {}
    # tau 1: P(silent) < 1, so every queued agent transmits; tau 0: P(silent) >= 0, none ever does
    for tau in (1, 0):
        sets = ["--set", "model.decoding=hierarchical", "--set", f"model.silence_threshold={tau}"]
        assert main(["evaluate", "--run", str(run), "--out", str(tmp_path / str(tau)), *sets]) == 0
        (stats,) = json.loads((tmp_path / str(tau) / "evaluation.json").read_text())["methods"].values()
        delivered[tau] = stats["delivered"]
    assert delivered[1] > 0 and delivered[0] == 0
    capsys.readouterr()


@pytest.mark.slow
def test_counterfactual_repair_study(pretrained_run, tmp_path, capsys, monkeypatch):
    import sys
    from pathlib import Path

    script = Path(__file__).parents[1] / "research" / "counterfactual_repair.py"
    transmitting = ["--set", "model.decoding=hierarchical", "--set", "model.silence_threshold=1"]
    assert main(["evaluate", "--run", str(pretrained_run), "--out", str(tmp_path), *transmitting]) == 0
    (evaluated,) = json.loads((tmp_path / "evaluation.json").read_text())["methods"].values()
    capsys.readouterr()
    monkeypatch.setattr(sys, "argv", [str(script), "--run", str(pretrained_run), *transmitting])
    run_as_main(script)
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["teacher"] == "wmmse" and result["episodes"] == 1
    # unrepaired, the DT plays exactly as `hodt evaluate` scores it
    assert result["dt"]["mean_ms"] == pytest.approx(evaluated["mean_ms"], rel=1e-12)
    # always transmitting, the DT is never silent: it misses no transmission, and every
    # transmit/silent error is an extra transmission
    assert result["missed"]["mean_ms"] == pytest.approx(result["dt"]["mean_ms"], rel=1e-12)
    assert result["extra"]["mean_ms"] == pytest.approx(result["transmit"]["mean_ms"], rel=1e-12)
    assert result["transmit"]["mean_ms"] != result["dt"]["mean_ms"]  # there are errors to repair
    for repair in ("dt", "transmit", "missed", "extra", "levels"):
        row = result[repair]
        parts = ("queued_accuracy", "silent_when_teacher_transmits", "transmit_when_teacher_silent",
                 "level_errors")
        assert sum(row[key] for key in parts) == pytest.approx(1.0)
    assert "gap_closed" in result["transmit"] and "gap_closed" in result["levels"]
