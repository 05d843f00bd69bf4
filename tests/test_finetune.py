"""Online fine-tuning: each loss by hand, targets, replay, the loop, resume, ablation switches, CLI."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import shutil

import numpy as np
import pytest
import torch
from scipy import stats

import hodt.train.finetune as finetune_module
from hodt import checkpoint
from hodt.cli import main
from hodt.data.dataset import collect, save
from hodt.data.dataset import load as load_dataset
from hodt.data.replay import Episode, ReplayBuffer
from hodt.envs.seeding import generators
from hodt.errors import UserError
from hodt.evaluate.scoring import evaluate_model
from hodt.models.critic import Critic, TwinCritics, polyak_update
from hodt.models.decision_transformer import DecisionTransformer, DTConfig
from hodt.models.io import load_policy
from hodt.scenarios import SCENARIOS
from hodt.train.episodes import make_episode
from hodt.train.finetune import FineTuner, finetune, lambda_rl_at
from hodt.train.losses import critic_regression, hybrid_actor_loss, td_target
from hodt.train.pretrain import build_model, pretrain
from scripts import run_as_main

# what fine-tuning adds to the shared tiny config (tests/conftest.py)
FINETUNE = {
    "finetune.iterations": 4,
    "finetune.checkpoint_every": 2,
    "finetune.exploration_epsilon": 0.2,
    # the kept policy is the last one, so that each switch shows in model.pt; selection has its tests
    "finetune.validation_episodes": 1,
    "finetune.validate_every": 1,
    "finetune.select_on_validation": False,
}


@pytest.fixture(scope="module")
def tiny_config(tiny_config):
    return tiny_config.but(**FINETUNE)


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory, tiny_config):
    folder = tmp_path_factory.mktemp("pretrained")
    runs = {}
    for scenario, policy in (("power", "itlinq"), ("beam", "max_gain")):
        path = folder / f"{scenario}.h5"
        save(collect(tiny_config(), SCENARIOS[scenario], policy, 3, 0, "cpu"), path)
        pretrain(tiny_config(), path, folder / scenario, "cpu")
        runs[scenario] = folder / scenario
    return runs


@pytest.fixture(scope="module")
def finished(pretrained, tmp_path_factory, tiny_config):
    run = tmp_path_factory.mktemp("finetuned") / "a"
    summary = finetune(tiny_config(), run, "cpu", pretrained=pretrained["power"])
    return run, summary


def rows(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def without_wall_clock(metrics):
    return [{k: v for k, v in row.items() if k != "wall_seconds"} for row in metrics]


def actor_weights(run):
    return torch.load(run / "model.pt", weights_only=True)["state_dict"]


# ---- losses, by hand -------------------------------------------------------------------------


def test_hybrid_actor_loss_matches_a_hand_computation():
    logits = torch.tensor([[0.0, math.log(3.0)]])  # pi = (1/4, 3/4)
    actions = torch.tensor([1])
    q = torch.tensor([[1.0, 3.0]])
    loss, info = hybrid_actor_loss(logits, actions, q, lambda_rl=2.0, lambda_entropy=0.5)
    ce = -math.log(0.75)
    entropy = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    # V = 1/4 + 9/4 = 2.5, A = (-1.5, 0.5); std of {-1.5, 0.5} (unbiased) = sqrt(2)
    sigma = math.sqrt(2.0)
    rl = -(0.25 * -1.5 + 0.75 * 0.5) / sigma  # = 0 by construction; its gradient is not
    assert info["ce"] == pytest.approx(ce)
    assert info["entropy"] == pytest.approx(entropy)
    assert info["sigma_a"] == pytest.approx(sigma)
    assert info["rl_loss"] == pytest.approx(rl, abs=1e-6)
    assert info["max_advantage"] == pytest.approx(0.5 / sigma)
    assert loss.item() == pytest.approx(ce + 2.0 * rl - 0.5 * entropy, abs=1e-6)


def test_kl_to_the_reference_policy_by_hand():
    logits = torch.tensor([[0.0, math.log(3.0)]], requires_grad=True)  # pi = (1/4, 3/4)
    reference = torch.tensor([[0.0, 0.0]])  # pi_ref = (1/2, 1/2)
    actions = torch.tensor([1])
    plain, _ = hybrid_actor_loss(logits, actions, None, 0.0, 0.0)
    loss, info = hybrid_actor_loss(logits, actions, None, 0.0, 0.0, reference_logits=reference, lambda_kl=3.0)
    kl = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)
    assert info["kl"] == pytest.approx(kl, rel=1e-6)
    assert (loss - plain).item() == pytest.approx(3.0 * kl, rel=1e-5)
    (grad,) = torch.autograd.grad(loss - plain, logits)
    assert grad[0, 1] > 0 > grad[0, 0]  # pulled back toward the uniform reference
    _, off = hybrid_actor_loss(logits, actions, None, 0.0, 0.0, reference_logits=reference, lambda_kl=0.0)
    assert off["kl"] == 0.0


def test_cross_entropy_skips_unmarked_samples():
    logits = torch.log(torch.tensor([[0.5, 0.5], [0.9, 0.1]]))
    actions = torch.tensor([0, 1])
    _, everything = hybrid_actor_loss(logits, actions, None, 0.0, 0.0)
    _, imitated = hybrid_actor_loss(logits, actions, None, 0.0, 0.0, imitate=torch.tensor([True, False]))
    assert everything["ce"] == pytest.approx(-(math.log(0.5) + math.log(0.1)) / 2, rel=1e-6)
    assert imitated["ce"] == pytest.approx(-math.log(0.5), rel=1e-6)
    assert imitated["entropy"] == everything["entropy"]  # the entropy still covers every sample


def test_weighted_cross_entropy_by_hand():
    logits = torch.log(torch.tensor([[0.5, 0.5], [0.9, 0.1], [0.2, 0.8]]))
    actions = torch.tensor([0, 1, 1])
    weights = torch.tensor([3.0, 1.0, 0.0])  # an empty queue weighs nothing
    _, weighted = hybrid_actor_loss(logits, actions, None, 0.0, 0.0, weights=weights)
    assert weighted["ce"] == pytest.approx(-(3 * math.log(0.5) + math.log(0.1)) / 4, rel=1e-6)
    marked = torch.tensor([False, True, True])
    _, both = hybrid_actor_loss(logits, actions, None, 0.0, 0.0, imitate=marked, weights=weights)
    assert both["ce"] == pytest.approx(-math.log(0.1), rel=1e-6)
    _, plain = hybrid_actor_loss(logits, actions, None, 0.0, 0.0)
    _, alike = hybrid_actor_loss(logits, actions, None, 0.0, 0.0, weights=torch.full((3,), 7.0))
    assert alike["ce"] == pytest.approx(plain["ce"], rel=1e-6)


def test_rl_gradient_moves_probability_toward_the_better_action():
    logits = torch.zeros(1, 2, requires_grad=True)
    q = torch.tensor([[0.0, 1.0]])
    loss, _ = hybrid_actor_loss(logits, torch.tensor([0]), q, lambda_rl=1.0, lambda_entropy=0.0)
    loss_ce, _ = hybrid_actor_loss(logits, torch.tensor([0]), None, lambda_rl=1.0, lambda_entropy=0.0)
    (grad,) = torch.autograd.grad(loss - loss_ce, logits)
    # A = (-0.5, 0.5), sigma = std{-0.5, 0.5} = sqrt(1/2); d(sum_a pi_a A_a)/dz_1 = 0.25 + 0.25 * 0.5 * 2 / 2
    assert grad[0, 1] < 0 < grad[0, 0]
    assert grad[0, 1].item() == pytest.approx(-0.25 / math.sqrt(0.5), rel=1e-5)


def test_td_target_and_critic_regression_by_hand():
    rewards = torch.tensor([1.0, -2.0])
    probs = torch.tensor([[0.5, 0.5], [1.0, 0.0]])
    min_q = torch.tensor([[2.0, 4.0], [10.0, -7.0]])
    has_next = torch.tensor([True, False])
    y = td_target(rewards, probs, min_q, has_next, gamma=0.9)
    assert torch.allclose(y, torch.tensor([1.0 + 0.9 * 3.0, -2.0]))
    q1 = torch.tensor([[0.0, 5.0], [1.0, 1.0]])
    q2 = torch.tensor([[1.0, 3.7], [0.0, 0.0]])
    actions = torch.tensor([1, 0])
    loss = critic_regression([q1, q2], actions, y)
    hand = ((5.0 - 3.7) ** 2 + (1.0 + 2.0) ** 2) / 2 + ((3.7 - 3.7) ** 2 + (0.0 + 2.0) ** 2) / 2
    assert loss.item() == pytest.approx(hand)


def test_team_critic_reward_by_hand():
    from hodt.train.episodes import scoped_rewards

    rewards = torch.tensor([[-1.0, -2.0, -6.0], [-3.0, 0.0, 0.0]], dtype=torch.float64)
    team = scoped_rewards(rewards, "team")
    assert torch.equal(team, torch.tensor([[-3.0] * 3, [-1.0] * 3], dtype=torch.float64))
    assert scoped_rewards(rewards, "own") is rewards


def test_the_expected_advantage_term_keeps_its_scale_whatever_the_rewards():
    def rl_gradient(scale):
        logits = torch.tensor([[0.3, -0.2, 0.1]], requires_grad=True)
        q = scale * torch.tensor([[0.0, 1.0, -2.0]])
        with_rl, _ = hybrid_actor_loss(logits, torch.tensor([1]), q, 1.0, 0.0)
        without, _ = hybrid_actor_loss(logits, torch.tensor([1]), None, 1.0, 0.0)
        return torch.autograd.grad(with_rl - without, logits)[0]

    # divided by sigma_A, the step does not shrink with the advantages (docs/finetuning.md)
    assert torch.allclose(rl_gradient(1e-3), rl_gradient(1.0), rtol=1e-4)


def test_polyak_moves_targets_by_exactly_kappa():
    critics = TwinCritics(x_dim=3, max_neighbors=2, num_actions=4, hidden=5)
    before = [p.clone() for p in critics.target.parameters()]
    with torch.no_grad():
        for p in critics.online.parameters():
            p.add_(1.0)
    polyak_update(critics.target, critics.online, 0.01)
    for old, new, online in zip(
        before, critics.target.parameters(), critics.online.parameters(), strict=True
    ):
        assert torch.allclose(new, old + 0.01 * (online - old), atol=1e-7)


def test_critic_reads_neighbor_actions_only_when_configured():
    torch.manual_seed(0)
    x = torch.randn(5, 7)
    mask = torch.tensor([[True, True, False]]).expand(5, 3)
    a = torch.zeros(5, 3, dtype=torch.long)
    b = a.clone()
    b[:, 1] = 2  # a real neighbor changes its action
    padded = a.clone()
    padded[:, 2] = 3  # a padded slot's value must not matter
    with_neighbors = Critic(7, 3, 4, 8, neighbor_actions=True)
    assert not torch.allclose(with_neighbors(x, a, mask), with_neighbors(x, b, mask))
    assert torch.equal(with_neighbors(x, a, mask), with_neighbors(x, padded, mask))
    local = Critic(7, 3, 4, 8, neighbor_actions=False)
    assert torch.equal(local(x, a, mask), local(x, b, mask))


# ---- replay ----------------------------------------------------------------------------------


def toy_episode(value: float, T=8, K=2) -> Episode:
    return Episode(
        x=torch.full((T, K, 3), value),
        returns=torch.zeros(T, K),
        actions=torch.zeros(T, K, dtype=torch.long),
        rewards=torch.zeros(T, K),
        neighbor_index=torch.tensor([[1], [0]]),
        neighbor_mask=torch.ones(K, 1, dtype=torch.bool),
        episode_return=value,
    )


def test_replay_favours_high_returns_and_keeps_the_anchor_share():
    replay = ReplayBuffer(context=4, capacity=3, anchor_fraction=0.25, return_weighted=True, temperature=1.0)
    replay.add_anchor(toy_episode(100.0))
    for value in (-3.0, -2.0, -1.0, 0.0, 1.0):  # capacity 3: -3 and -2 are evicted
        replay.add(toy_episode(value))
    assert [e.episode_return for e in replay.online] == [-1.0, 0.0, 1.0]
    generator = torch.Generator().manual_seed(0)
    counts = {}
    for _ in range(200):
        batch = replay.sample(8, generator)
        assert int(batch.anchor.sum()) == 2  # round(8 * 0.25), every batch
        assert torch.all(batch.x[batch.anchor][..., 0] == 100.0)
        for value in batch.x[~batch.anchor][:, 0, 0].tolist():
            counts[value] = counts.get(value, 0) + 1
    assert counts[1.0] > counts[0.0] > counts[-1.0]
    uniform = ReplayBuffer(
        context=4, capacity=3, anchor_fraction=0.25, return_weighted=False, temperature=1.0
    )
    for value in (-1.0, 0.0, 1.0):
        uniform.add(toy_episode(value))
    anchor_p, online_p = uniform.probabilities()
    assert np.allclose(online_p, 1 / 3)


def test_replay_blocks_are_aligned_to_context_starts():
    replay = ReplayBuffer(context=4, capacity=3, anchor_fraction=0.0, return_weighted=False, temperature=1.0)
    replay.add(toy_episode(0.0, T=10))  # blocks start at 0 and 4; slots 8-9 never start a block
    batch = replay.sample(64, torch.Generator().manual_seed(1))
    assert set(batch.slots[:, 0].tolist()) == {0, 4}
    assert torch.equal(batch.has_next, torch.ones(64, dtype=torch.bool))


# ---- the loop --------------------------------------------------------------------------------


@pytest.mark.slow
def test_run_folder_and_metrics(finished):
    run, summary = finished
    for name in (
        "config.json",
        "metrics.jsonl",
        "checkpoint.pt",
        "model.pt",
        "learning_curve.png",
        "summary.json",
    ):
        assert (run / name).is_file(), name
    metrics = rows(run)
    assert [m["iteration"] for m in metrics] == [1, 2, 3, 4]
    for key in (
        "exploratory_return",
        "eval_return",
        "eval_mean_delay_ms",
        "critic_loss",
        "ce",
        "rl_loss",
        "entropy",
        "lambda_rl",
        "sigma_a",
        "wall_seconds",
    ):
        assert key in metrics[0], key
    assert metrics[0]["actor_frozen"] and metrics[0]["ce"] is None  # critic warm-up
    assert [m["lambda_rl"] for m in metrics] == [0.0, 0.5, 1.0, 1.0]
    # one exploratory episode per iteration, and the validation episodes of each of the 4 + 1
    # policies scored (every iteration's and the last one)
    resolved = json.loads((run / "config.json").read_text())["config"]
    validation = 5 * resolved["finetune"]["validation_episodes"]
    assert summary["online_episodes"] == {"exploratory": 4, "validation": validation, "total": 4 + validation}
    assert summary["interaction_episodes"] == 4 + validation and validation > 0
    assert sorted(p.name for p in (run / "replay").iterdir()) == [f"episode_{i:04d}.pt" for i in range(1, 5)]
    explored = [checkpoint.load(run / "replay" / f"episode_{i:04d}.pt")["explored"] for i in range(1, 5)]
    fractions = [float(e.float().mean()) for e in explored]
    assert fractions == pytest.approx([m["explored_fraction"] for m in metrics])


@pytest.mark.slow
def test_first_evaluation_is_the_pretrained_policy_on_the_common_episode(pretrained, finished, tiny_config):
    """The evaluation rows of the batched rollout see no exploration and no other episode."""
    run, _ = finished
    model, state = load_policy(pretrained["power"] / "model.pt")
    alone = evaluate_model(model, tiny_config(), "power", state["target_return"], "cpu")
    first = rows(run)[0]
    assert first["eval_mean_delay_ms"] == pytest.approx(alone["mean_ms"], rel=1e-12)
    assert first["eval_return"] == pytest.approx(alone["return"], rel=1e-12)


@pytest.mark.slow
def test_running_max_target_follows_the_exploratory_episodes(pretrained, finished, tmp_path, tiny_config):
    run, summary = finished
    best = summary["initial_target_return"]
    for row in rows(run):
        episode = checkpoint.load(run / "replay" / f"episode_{row['iteration']:04d}.pt")
        best = max(best, float(episode["rewards"].sum(0).double().mean()))
        assert row["target_return"] == pytest.approx(best)
    fixed = finetune(
        tiny_config(**{"finetune.running_max_target": False}),
        tmp_path / "fixed",
        "cpu",
        pretrained=pretrained["power"],
    )
    assert {row["target_return"] for row in rows(tmp_path / "fixed")} == {fixed["initial_target_return"]}


def killed_in_iteration_four(config, run, pretrained_run, monkeypatch) -> None:
    """Fine-tune into ``run`` and interrupt it in iteration 4, after the checkpoint of iteration 2."""
    real = finetune_module.rollout
    calls = []

    def crash_in_iteration_four(*args, **kwargs):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(finetune_module, "rollout", crash_in_iteration_four)
    with pytest.raises(KeyboardInterrupt):
        finetune(config, run, "cpu", pretrained=pretrained_run)
    assert checkpoint.load(run / "checkpoint.pt")["iteration"] == 2  # checkpoint_every = 2
    monkeypatch.setattr(finetune_module, "rollout", real)


def killed_in_iteration_four_and_resumed(config, run, pretrained_run, monkeypatch) -> None:
    killed_in_iteration_four(config, run, pretrained_run, monkeypatch)
    finetune(config, run, "cpu", pretrained=pretrained_run, resume=True)


@pytest.mark.slow
def test_resume_after_interruption_is_exact(pretrained, finished, tmp_path, monkeypatch, tiny_config):
    run_a, _ = finished
    run_b = tmp_path / "b"
    killed_in_iteration_four_and_resumed(tiny_config(), run_b, pretrained["power"], monkeypatch)
    a, b = actor_weights(run_a), actor_weights(run_b)
    for name in a:
        assert torch.equal(a[name], b[name]), name
    assert without_wall_clock(rows(run_a)) == without_wall_clock(rows(run_b))
    ca, cb = checkpoint.load(run_a / "checkpoint.pt"), checkpoint.load(run_b / "checkpoint.pt")
    for name, value in ca["tuner"]["critics"].items():
        assert torch.equal(value, cb["tuner"]["critics"][name]), name


@pytest.mark.slow
@pytest.mark.parametrize("select", [True, False])
def test_a_killed_run_leaves_the_policy_kept_at_its_last_checkpoint(pretrained, tmp_path, monkeypatch,
                                                                    capsys, select, tiny_config):
    config = tiny_config(**{"finetune.select_on_validation": select})
    run = tmp_path / "killed"
    killed_in_iteration_four(config, run, pretrained["power"], monkeypatch)
    saved = checkpoint.load(run / "checkpoint.pt")
    assert not (run / "summary.json").exists()
    kept = saved["selected_weights"] if select else saved["tuner"]["actor"]
    written = actor_weights(run)
    assert all(torch.equal(written[name], kept[name]) for name in kept)
    # iteration 2 updated the actor after validation scored it, so the two choices differ here
    actor = saved["tuner"]["actor"]
    assert select != all(torch.equal(written[name], actor[name]) for name in actor)
    assert main(["evaluate", "--run", str(run)]) == 0
    assert "has not finished" in capsys.readouterr().err


@pytest.mark.slow
def test_resume_after_interruption_with_a_small_replay_buffer_is_exact(
    pretrained, tmp_path, monkeypatch, tiny_config
):
    # one online episode in replay: iteration 3 drops episode 2 from the buffer, but a run killed in
    # iteration 4 resumes from iteration 2's checkpoint, whose buffer holds it
    config = tiny_config(**{"finetune.replay_episodes": 1})
    run_a, run_b = tmp_path / "a", tmp_path / "b"
    finetune(config, run_a, "cpu", pretrained=pretrained["power"])
    assert sorted(p.name for p in (run_a / "replay").iterdir()) == ["episode_0004.pt"]
    killed_in_iteration_four_and_resumed(config, run_b, pretrained["power"], monkeypatch)
    a, b = actor_weights(run_a), actor_weights(run_b)
    assert all(torch.equal(a[name], b[name]) for name in a)
    assert without_wall_clock(rows(run_a)) == without_wall_clock(rows(run_b))


@pytest.mark.slow
def test_a_finished_run_extended_with_more_iterations_equals_the_longer_run(
    pretrained, finished, tmp_path, tiny_config
):
    run_a, _ = finished  # 4 iterations
    run_b = tmp_path / "short"
    finetune(tiny_config(**{"finetune.iterations": 2}), run_b, "cpu", pretrained=pretrained["power"])
    with pytest.raises(Exception, match="cannot shorten"):
        finetune(tiny_config(**{"finetune.iterations": 1}), run_b, "cpu", pretrained=pretrained["power"],
                 resume=True)
    summary = finetune(tiny_config(), run_b, "cpu", pretrained=pretrained["power"], resume=True)
    assert summary["iterations"] == 4
    assert without_wall_clock(rows(run_a)) == without_wall_clock(rows(run_b))
    a, b = actor_weights(run_a), actor_weights(run_b)
    assert all(torch.equal(a[name], b[name]) for name in a)
    assert json.loads((run_b / "config.json").read_text())["config"]["finetune"]["iterations"] == 4


def test_snapshots_hold_the_actor_after_each_checkpoint_iteration(pretrained, finished, tmp_path,
                                                                  tiny_config):
    """Snapshot 2 of the 4-iteration run is the actor a 2-iteration run ends with (its model.pt: the
    tiny config keeps the last policy), and the last snapshot is the run's own last actor."""
    run, _ = finished
    snapshots = sorted(path.name for path in (run / "snapshots").iterdir())
    assert snapshots == ["iteration_0002", "iteration_0004"]  # checkpoint_every 2, 4 iterations
    short = tmp_path / "short"
    finetune(tiny_config(**{"finetune.iterations": 2}), short, "cpu", pretrained=pretrained["power"])
    for snapshot, reference in (("iteration_0002", short), ("iteration_0004", run)):
        model, state = load_policy(run / "snapshots" / snapshot / "model.pt")
        expected = actor_weights(reference)
        assert all(torch.equal(model.state_dict()[name], expected[name]) for name in expected), snapshot
        assert state["stage"] == "finetuned"
    off = tmp_path / "off"
    finetune(tiny_config(**{"finetune.iterations": 2, "finetune.snapshots": False}), off, "cpu",
             pretrained=pretrained["power"])
    assert not (off / "snapshots").exists()
    assert all(torch.equal(actor_weights(off)[n], actor_weights(short)[n]) for n in actor_weights(off))


@pytest.mark.slow
def test_resume_with_another_config_is_refused(pretrained, finished, tiny_config):
    run, _ = finished
    with pytest.raises(Exception, match="different config"):
        finetune(
            tiny_config(**{"finetune.lambda_rl": 0.5}),
            run,
            "cpu",
            pretrained=pretrained["power"],
            resume=True,
        )


def test_validation_every_n_iterations_scores_only_those_policies_and_counts_them(tmp_path, tiny_config,
                                                                                pretrained):
    config = tiny_config(**{"finetune.iterations": 5, "finetune.validate_every": 2,
                            "finetune.validation_episodes": 2, "finetune.select_on_validation": True})
    summary = finetune(config, tmp_path / "run", "cpu", pretrained=pretrained["power"])
    scored = [m["iteration"] for m in rows(tmp_path / "run") if m["validation_score"] is not None]
    assert scored == [1, 3, 5]  # the policies after 0, 2 and 4 updates, then the last one
    assert summary["last"]["validation_score"] is not None
    assert summary["selected"]["policy_iteration"] in (0, 2, 4, 5)
    assert summary["online_episodes"] == {"exploratory": 5, "validation": 8, "total": 13}


def test_validation_on_delay_scores_minus_each_validation_episodes_mean_delay(tmp_path, tiny_config,
                                                                              pretrained):
    """With validation_cost = delay the batched rollout's validation rows give minus the mean delay
    the same policy has on the same validation episodes played alone."""
    from hodt.evaluate.delays import per_episode_ms
    from hodt.evaluate.scoring import play_model

    config = tiny_config(**{"finetune.iterations": 3, "finetune.validate_every": 2,
                            "finetune.validation_episodes": 3, "finetune.select_on_validation": True,
                            "finetune.validation_cost": "delay", "finetune.selection_rule": "paired"})
    summary = finetune(config, tmp_path / "run", "cpu", pretrained=pretrained["power"])
    first = rows(tmp_path / "run")[0]
    start, state = load_policy(pretrained["power"] / "model.pt")
    keys = [("validation", config.finetune.seed, j) for j in range(3)]
    alone = play_model(start, state["target_return"], SCENARIOS["power"], config, "validation",
                       config.finetune.seed, keys, "cpu")
    delays = per_episode_ms(alone.delays, 3)
    assert first["validation_returns"] == pytest.approx([-d for d in delays], rel=1e-9)
    assert all(d > 0 for d in delays) and len(set(delays)) == 3  # three different episodes
    assert first["validation_score"] == pytest.approx(-1.0)  # relative to itself
    last = summary["last"]["validation_returns"]
    assert len(last) == 3 and all(v < 0 for v in last)  # the last policy is scored in delay too


def test_the_default_budget_is_the_papers_200_episodes():
    from hodt.config import online_episodes
    from hodt.scenarios import load_config

    for scenario in ("power", "beam"):
        for algorithm in ("hodt", "paper"):
            config = load_config("paper", scenario=scenario, algorithm=algorithm)
            assert online_episodes(config.finetune)["total"] == 200, (scenario, algorithm)


@pytest.mark.slow
@pytest.mark.parametrize("criterion", ["mean", "relative"])
def test_selection_keeps_the_policy_with_the_best_validation_score(
    pretrained, tmp_path, criterion, tiny_config
):
    from hodt.evaluate.scoring import validation_returns
    from hodt.train.finetune import validation_score

    run = tmp_path / "selected"
    config = tiny_config(**{"finetune.select_on_validation": True, "finetune.validation_episodes": 2,
                            "finetune.validation_criterion": criterion})
    summary = finetune(config, run, "cpu", pretrained=pretrained["power"])
    metrics = rows(run)
    reference = metrics[0]["validation_returns"]  # the pretrained policy's, episode by episode
    for m in metrics:  # the logged score is the criterion applied to the logged returns
        assert m["validation_return"] == pytest.approx(np.mean(m["validation_returns"]), rel=1e-12)
        by_hand = (np.mean(m["validation_returns"]) if criterion == "mean" else
                   np.mean([r / abs(q) for r, q in zip(m["validation_returns"], reference, strict=True)]))
        assert m["validation_score"] == pytest.approx(by_hand, rel=1e-12)
    if criterion == "relative":
        assert metrics[0]["validation_score"] == pytest.approx(-1.0)
    played = [m["validation_score"] for m in metrics] + [summary["last"]["validation_score"]]
    selected = summary["selected"]
    assert selected["validation_score"] == max(played)
    assert played.index(max(played)) == selected["policy_iteration"]
    assert all(m["validation_return"] != m["eval_return"] for m in metrics)  # other episodes
    model, state = load_policy(run / "model.pt")
    assert state["target_return"] == selected["target_return"]
    again = evaluate_model(model, config, "power", state["target_return"], "cpu")
    assert again["mean_ms"] == pytest.approx(summary["final"]["mean_ms"], rel=1e-9)
    keys = [("validation", 0, j) for j in range(2)]
    returns = validation_returns(model, config, "power", state["target_return"], keys, "cpu")
    score = validation_score(returns, reference, criterion)
    assert score == pytest.approx(selected["validation_score"], rel=1e-9)
    if selected["policy_iteration"] == 0:  # nothing beat the pretrained policy: it is kept unchanged
        start, _ = load_policy(pretrained["power"] / "model.pt")
        assert all(torch.equal(v, model.state_dict()[k]) for k, v in start.state_dict().items())
    if selected["policy_iteration"] == summary["iterations"]:  # the last policy is the kept one
        assert not (run / "last").exists()
    else:  # the last policy is saved beside the kept one, and scores what summary.json says
        last, last_state = load_policy(run / "last" / "model.pt")
        assert last_state["target_return"] == summary["target_return"]
        scored = evaluate_model(last, config, "power", last_state["target_return"], "cpu")
        assert scored["mean_ms"] == pytest.approx(summary["last"]["mean_ms"], rel=1e-9)
        trained = torch.load(run / "checkpoint.pt", weights_only=True)["tuner"]["actor"]
        assert all(torch.equal(v, last.state_dict()[k]) for k, v in trained.items())


def _reference_matches_actor(tuner) -> bool:
    actor, reference = tuner.actor.state_dict(), tuner.reference_actor.state_dict()
    return all(torch.equal(actor[name], reference[name]) for name in actor)


@pytest.mark.slow
@pytest.mark.parametrize("reference", ["initial", "selected"])
def test_the_kl_trust_region_is_centred_where_kl_reference_says(
    pretrained, tmp_path, monkeypatch, reference, tiny_config
):
    # every policy scores higher than the one before, so validation selects each in turn
    scores = iter(range(1000))
    monkeypatch.setattr(finetune_module, "validation_score", lambda *args: float(next(scores)))
    real_step = finetune_module.FineTuner.actor_step
    centred = []

    def spy(self, batch, lambda_rl):
        centred.append(_reference_matches_actor(self))
        return real_step(self, batch, lambda_rl)

    monkeypatch.setattr(finetune_module.FineTuner, "actor_step", spy)
    config = tiny_config(**{"finetune.lambda_kl": 1.0, "finetune.kl_reference": reference})
    summary = finetune(config, tmp_path / reference, "cpu", pretrained=pretrained["power"])
    assert summary["selected"]["policy_iteration"] == 4
    # 3 trained iterations (one of warm-up) of 2 actor steps; dropout is 0, so a reference equal
    # to the actor has the same weights exactly
    if reference == "selected":  # moved to the policy that played, before that iteration's updates
        assert centred == [True, False] * 3
    else:  # the pretrained policy throughout (the warm-up iteration leaves the actor unchanged)
        assert centred == [True] + [False] * 5


@pytest.mark.slow
def test_resume_rebuilds_the_selected_kl_reference(pretrained, tmp_path, monkeypatch, tiny_config):
    # validation prefers the policy after iteration 1 to every later one, so the reference a resumed
    # run needs in iterations 3 and 4 is the one the checkpoint of iteration 2 stores
    by_returns: dict = {}

    def score(returns, *_):
        key = tuple(returns)
        if key not in by_returns:
            by_returns[key] = [0.0, 1.0][len(by_returns)] if len(by_returns) < 2 else 0.5
        return by_returns[key]

    monkeypatch.setattr(finetune_module, "validation_score", score)
    config = tiny_config(**{"finetune.lambda_kl": 1.0, "finetune.kl_reference": "selected",
                            "finetune.critic_warmup_iterations": 0})
    run_a, run_b = tmp_path / "a", tmp_path / "b"
    summary = finetune(config, run_a, "cpu", pretrained=pretrained["power"])
    assert summary["selected"]["policy_iteration"] == 1
    killed_in_iteration_four_and_resumed(config, run_b, pretrained["power"], monkeypatch)
    a, b = actor_weights(run_a), actor_weights(run_b)
    assert all(torch.equal(a[name], b[name]) for name in a)
    initial = finetune(tiny_config(**{"finetune.lambda_kl": 1.0, "finetune.critic_warmup_iterations": 0}),
                       tmp_path / "initial", "cpu", pretrained=pretrained["power"])
    assert initial["selected"]["policy_iteration"] == 1
    c = actor_weights(tmp_path / "initial")
    assert any(not torch.equal(a[name], c[name]) for name in a)  # the moved reference mattered


def test_relative_validation_score_weighs_every_episode_alike():
    from hodt.train.finetune import validation_score

    reference = [-100.0, -10_000.0]  # a light and a heavy drop
    lighter_heavy = [-100.0, -9_000.0]  # 10% better on the heavy drop only
    lighter_light = [-50.0, -10_000.0]  # 50% better on the light drop only
    mean_heavy, mean_light = (validation_score(r, reference, "mean") for r in (lighter_heavy, lighter_light))
    assert mean_heavy > mean_light
    assert validation_score(lighter_light, reference, "relative") == pytest.approx(-0.75)
    assert validation_score(lighter_heavy, reference, "relative") == pytest.approx(-0.95)


@pytest.mark.slow
def test_a_selected_kl_reference_without_a_trust_region_changes_nothing(
    pretrained, finished, tmp_path, tiny_config
):
    # power's scenario default is kl_reference = selected; turning the trust region off must still run
    run, _ = finished  # lambda_kl = 0, kl_reference = initial
    other = tmp_path / "selected"
    config = tiny_config(**{"finetune.kl_reference": "selected"})
    finetune(config, other, "cpu", pretrained=pretrained["power"])
    a, b = actor_weights(run), actor_weights(other)
    assert all(torch.equal(a[name], b[name]) for name in a)


@pytest.mark.slow
def test_validation_episodes_only_watch_training(pretrained, finished, tmp_path, tiny_config):
    """More validation episodes change which policy is kept, never the training itself: the
    exploration, evaluation and updates of every iteration stay the same, so that two selection
    rules can be compared on one trajectory."""
    run, _ = finished
    watched = tmp_path / "three_validation_episodes"
    config = tiny_config(**{"finetune.validation_episodes": 3})
    finetune(config, watched, "cpu", pretrained=pretrained["power"])
    a, b = actor_weights(run), actor_weights(watched)
    assert all(torch.equal(a[name], b[name]) for name in a)
    for one, three in zip(rows(run), rows(watched), strict=True):
        # the same episode, up to the last bit: the simulator's batched matmul (torch.bmm over the
        # episodes) may round differently in a larger batch
        assert three["validation_returns"][:1] == pytest.approx(one["validation_returns"], rel=1e-12)
        assert len(three["validation_returns"]) == 3
        for key in ("eval_return", "exploratory_return", "critic_loss", "ce", "rl_loss"):
            assert three[key] == one[key], key


def test_selection_without_validation_episodes_is_refused(tiny_config):
    with pytest.raises(Exception, match="validation_episodes"):
        tiny_config(**{"finetune.select_on_validation": True, "finetune.validation_episodes": 0})


@pytest.mark.slow
def test_beam_finetuning_and_training_from_scratch(pretrained, tmp_path, tiny_config):
    beam = finetune(tiny_config(), tmp_path / "beam", "cpu", pretrained=pretrained["beam"])
    assert beam["scenario"] == "beam" and beam["final"]["delivered"] > 0
    scratch = finetune(tiny_config(), tmp_path / "scratch", "cpu", scratch_scenario="power")
    assert scratch["stage"] == "scratch" and scratch["online_episodes"]["exploratory"] == 5
    assert (tmp_path / "scratch" / "replay" / "episode_0000.pt").is_file()


def test_scenario_defaults_sit_between_the_preset_and_the_user():
    from hodt.scenarios import load_config as scenario_config

    assert scenario_config("paper", scenario="beam").finetune.lambda_rl == 5.0
    power, beam, plain = (scenario_config("paper", scenario=name).finetune
                          for name in ("power", "beam", None))
    assert plain.lambda_rl == 1.0 and power.lambda_rl == 6.0
    assert power.lambda_kl == 1.0
    assert (power.critic_reward_scope, power.kl_reference) == ("team", "selected")
    assert (beam.critic_reward_scope, beam.kl_reference) == ("own", "initial") == (
        plain.critic_reward_scope, plain.kl_reference)
    assert beam.lambda_kl == 0.0 == plain.lambda_kl
    assert (beam.validation_episodes, power.validation_episodes, plain.validation_episodes) == (8, 16, 2)
    assert (beam.iterations, power.iterations) == (160, 136)  # the paper preset's budget
    assert (power.selection_rule, power.validation_cost) == ("paired", "delay")
    quick = scenario_config("quick", scenario="power")
    assert (quick.finetune.selection_rule, quick.model.decoding) == ("best", "greedy")  # the quick preset's
    paper_power = scenario_config("paper", scenario="power")
    assert (paper_power.model.decoding, paper_power.model.silence_threshold) == ("hierarchical", 0.8)
    assert paper_power.pretrain.loss_weighting == "backlog" and paper_power.model.cap_return_to_go
    assert paper_power.reproduce.dataset_polish_sweeps == 10
    assert paper_power.baselines.wmmse_polish_sweeps == 0  # the scored WMMSE stays the paper's
    assert scenario_config("quick", scenario="beam").finetune.iterations == 20  # the quick preset's
    assert scenario_config("paper", {"finetune.lambda_kl": 0.0}, scenario="power").finetune.lambda_kl == 0.0
    # a value the user sets wins, the global default included
    assert scenario_config("paper", {"finetune.lambda_rl": 1.0}, scenario="beam").finetune.lambda_rl == 1.0
    with pytest.raises(Exception, match="unknown scenario"):
        scenario_config("paper", scenario="radar")


def test_mixed_batch_episode_draws_what_it_draws_alone():
    mixed = generators("exploration", 0, [("exploration", 3, 1), ("evaluation", 4, 0)], "fading")
    alone = generators("evaluation", 4, [0], "fading")
    assert torch.equal(torch.randn(5, generator=mixed[1]), torch.randn(5, generator=alone[0]))


# ---- each switch's own effect ----------------------------------------------------------------

ACTIONS, NEIGHBORS = 4, 2


def toy_tuner(tiny_config, **switches) -> FineTuner:
    """A FineTuner of a tiny random transformer; the same weights for the same switches."""
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(num_actions=ACTIONS, own_features=3, shared_features=2,
                                         max_neighbors=NEIGHBORS, context=4, max_slots=8, d_model=16,
                                         n_layer=1, n_head=2, dropout=0.0))
    return FineTuner(model, tiny_config(**switches))


def toy_batch(tuner, seed=0, explored=False, size=8, T=8, K=3):
    """A batch of one random episode of K agents on a ring, every action exploratory or none."""
    g = torch.Generator().manual_seed(seed)
    ring = torch.stack([(torch.arange(K) - 1) % K, (torch.arange(K) + 1) % K], dim=-1)
    episode = Episode(
        x=torch.randn(T, K, tuner.actor.config.x_dim, generator=g),
        returns=torch.randn(T, K, generator=g),
        actions=torch.randint(ACTIONS, (T, K), generator=g),
        rewards=torch.randn(T, K, generator=g),
        neighbor_index=ring,
        neighbor_mask=torch.ones(K, NEIGHBORS, dtype=torch.bool),
        episode_return=0.0,
        explored=torch.full((T, K), explored),
    )
    replay = ReplayBuffer(context=4, capacity=1, anchor_fraction=0.0, return_weighted=False, temperature=1.0)
    replay.add(episode)
    return replay.sample(size, g)


def weights(module) -> dict:
    return {name: value.detach().clone() for name, value in module.state_dict().items()}


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[name], b[name]) for name in a)


def critic_inputs(batch):
    mask = batch.neighbor_mask[:, None].expand_as(batch.neighbor_actions)
    return batch.x, batch.neighbor_actions, mask


def test_kl_is_zero_at_lambda_kl_zero_and_positive_once_the_actor_moved(tiny_config):
    fast = {"finetune.actor_learning_rate": 1e-2}  # so that a few steps move the actor visibly
    off = toy_tuner(tiny_config, **fast, **{"finetune.lambda_kl": 0.0})
    on = toy_tuner(tiny_config, **fast, **{"finetune.lambda_kl": 1.0})
    batch = toy_batch(on)
    assert off.reference_actor is None
    off_kl = [off.actor_step(batch, 0.0)["kl"] for _ in range(3)]
    on_kl = [on.actor_step(batch, 0.0)["kl"] for _ in range(3)]
    assert off_kl == [0.0] * 3
    assert on_kl[0] == pytest.approx(0.0, abs=1e-7)  # the actor starts at the reference
    assert on_kl[-1] > 1e-4


def test_one_critic_without_twin_critics(tiny_config):
    single = toy_tuner(tiny_config, **{"finetune.twin_critics": False})
    twin = toy_tuner(tiny_config, **{"finetune.twin_critics": True})
    assert len(single.critics.online) == len(single.critics.target) == 1
    assert len(twin.critics.online) == len(twin.critics.target) == 2
    inputs = critic_inputs(toy_batch(single))
    # the bootstrap is the one target critic's value, and the twins' minimum with two
    assert torch.equal(single.critics.target_minimum(*inputs), single.critics.target[0](*inputs))
    both = torch.stack([critic(*inputs) for critic in twin.critics.target])
    assert torch.equal(twin.critics.target_minimum(*inputs), both.amin(0))
    assert not torch.equal(both[0], both[1])


@pytest.mark.parametrize("reads", [True, False])
def test_the_critic_reads_neighbor_actions_only_with_neighbor_actions(tiny_config, reads):
    tuner = toy_tuner(tiny_config, **{"finetune.neighbor_actions": reads})
    x, neighbor_actions, mask = critic_inputs(toy_batch(tuner))
    other = (neighbor_actions + 1) % ACTIONS  # every neighbor plays another action
    for critic in tuner.critics.online:
        assert torch.equal(critic(x, neighbor_actions, mask), critic(x, other, mask)) != reads


def test_cross_entropy_leaves_exploratory_actions_out_unless_imitate_exploration(tiny_config):
    left_out = toy_tuner(tiny_config, **{"finetune.imitate_exploration": False})
    imitated = toy_tuner(tiny_config, **{"finetune.imitate_exploration": True})
    batch = toy_batch(left_out, explored=True)  # every action of the batch is exploratory
    assert left_out.actor_step(batch, 0.0)["ce"] == 0.0
    assert imitated.actor_step(batch, 0.0)["ce"] > 0.0


def test_replay_draws_each_blocks_cross_entropy_weights_with_its_actions(tiny_config):
    g = torch.Generator().manual_seed(3)
    T, K = 8, 3
    actions = torch.randint(ACTIONS, (T, K), generator=g)
    ring = torch.stack([(torch.arange(K) - 1) % K, (torch.arange(K) + 1) % K], dim=-1)
    common = dict(x=torch.randn(T, K, 5), returns=torch.randn(T, K), rewards=torch.randn(T, K),
                  neighbor_index=ring, neighbor_mask=torch.ones(K, NEIGHBORS, dtype=torch.bool),
                  episode_return=0.0)
    replay = ReplayBuffer(context=4, capacity=2, anchor_fraction=0.0, return_weighted=False, temperature=1.0)
    replay.add(Episode(actions=actions, weights=actions.float() * 10, **common))  # weight = 10 x action
    batch = replay.sample(16, g)
    assert torch.equal(batch.weights, batch.actions.float() * 10)
    replay.add(Episode(actions=actions, **common))
    with pytest.raises(ValueError, match="carry cross-entropy weights and others do not"):
        for _ in range(20):
            replay.sample(16, g)


def test_backlog_weighting_weighs_the_actors_cross_entropy_by_each_agent_slots_backlog(tiny_config):
    tuner = toy_tuner(tiny_config)
    batch = toy_batch(tuner)
    weighted = dataclasses.replace(batch, weights=torch.rand(batch.actions.shape))
    assert toy_tuner(tiny_config).actor_step(batch, 0.0)["ce"] != tuner.actor_step(weighted, 0.0)["ce"]


@pytest.mark.slow
def test_backlog_weighted_finetuning_replays_the_backlog_of_every_episode(pretrained, tmp_path, monkeypatch,
                                                                         tiny_config):
    from hodt.envs.power import OWN_FEATURES

    drawn = []
    real = ReplayBuffer.sample

    def spy(self, batch, generator):
        sample = real(self, batch, generator)
        drawn.append((self, sample))
        return sample

    monkeypatch.setattr(ReplayBuffer, "sample", spy)
    config = tiny_config(**{"finetune.loss_weighting": "backlog", "finetune.anchor_episodes": 1})
    finetune(config, tmp_path / "run", "cpu", pretrained=pretrained["power"])
    replay = drawn[-1][0]
    backlog = OWN_FEATURES.index("backlog_bits")
    dataset = load_dataset(pretrained["power"].parent / "power.h5")
    best = int(np.argmax(dataset.episode_returns.mean(axis=1)))
    assert torch.equal(replay.anchors[0].weights, torch.as_tensor(dataset.own[best][..., backlog]).float())
    played = checkpoint.load(tmp_path / "run" / "replay" / "episode_0004.pt")["own"]
    assert torch.equal(replay.online[-1].weights, torch.as_tensor(played)[..., backlog].float())
    assert all(sample.weights is not None for _, sample in drawn)


@pytest.mark.parametrize("lambda_rl", [0.0, 1.0])
def test_the_critic_reaches_the_actor_only_through_lambda_rl(tiny_config, lambda_rl):
    a, b = toy_tuner(tiny_config), toy_tuner(tiny_config)
    with torch.no_grad():  # b's critics are another function altogether
        for parameter in b.critics.online.parameters():
            parameter.normal_()
    batch = toy_batch(a)
    info = a.actor_step(batch, lambda_rl)
    b.actor_step(batch, lambda_rl)
    assert same(weights(a.actor), weights(b.actor)) == (lambda_rl == 0.0)
    assert (info["sigma_a"] > 0) == (lambda_rl > 0)


@pytest.mark.parametrize("polyak", [1.0, 0.01])
def test_polyak_one_makes_the_targets_copies_of_the_online_networks(tiny_config, polyak):
    tuner = toy_tuner(tiny_config, **{"finetune.polyak": polyak})
    batch = toy_batch(tuner)
    tuner.critic_step(batch)
    tuner.actor_step(batch, 1.0)
    copies = same(weights(tuner.critics.target), weights(tuner.critics.online))
    assert copies == same(weights(tuner.target_actor), weights(tuner.actor)) == (polyak == 1.0)


def test_lambda_rl_is_zero_in_the_critic_warm_up_then_ramps_linearly(tiny_config):
    ramp = {"finetune.lambda_rl": 6.0, "finetune.critic_warmup_iterations": 2}
    f = tiny_config(**ramp, **{"finetune.lambda_rl_ramp_iterations": 4}).finetune
    assert [lambda_rl_at(f, i) for i in range(1, 9)] == [0.0, 0.0, 1.5, 3.0, 4.5, 6.0, 6.0, 6.0]
    f = tiny_config(**ramp, **{"finetune.lambda_rl_ramp_iterations": 0}).finetune
    assert [lambda_rl_at(f, i) for i in range(1, 5)] == [0.0, 0.0, 6.0, 6.0]


@pytest.mark.slow
def test_the_actor_is_frozen_during_the_critic_warm_up(pretrained, finished, tmp_path, tiny_config):
    run = tmp_path / "warm_up_only"
    config = tiny_config(**{"finetune.iterations": 2, "finetune.critic_warmup_iterations": 2})
    finetune(config, run, "cpu", pretrained=pretrained["power"])
    start = torch.load(pretrained["power"] / "model.pt", weights_only=True)["state_dict"]
    assert same(actor_weights(run), start)  # model.pt is the last actor (select_on_validation off)
    assert all(row["actor_frozen"] and row["ce"] is None and row["critic_loss"] for row in rows(run))
    assert not same(actor_weights(finished[0]), start)  # one warm-up iteration of four: it moved


@pytest.mark.slow
@pytest.mark.parametrize("anchors", [0, 1])
def test_batches_hold_anchor_episodes_only_with_anchor_episodes(
    pretrained, tmp_path, monkeypatch, tiny_config, anchors
):
    real = ReplayBuffer.sample
    drawn = []

    def spy(self, batch, generator):
        sample = real(self, batch, generator)
        drawn.append(int(sample.anchor.sum()))
        return sample

    monkeypatch.setattr(ReplayBuffer, "sample", spy)
    config = tiny_config(**{"finetune.anchor_episodes": anchors, "finetune.anchor_fraction": 0.5})
    finetune(config, tmp_path / "run", "cpu", pretrained=pretrained["power"])
    assert drawn and set(drawn) == {config.finetune.batch_size // 2 if anchors else 0}


@pytest.mark.slow
def test_no_exploratory_action_at_exploration_epsilon_zero(pretrained, finished, tmp_path, tiny_config):
    run = tmp_path / "greedy"
    finetune(tiny_config(**{"finetune.exploration_epsilon": 0.0}), run, "cpu", pretrained=pretrained["power"])
    for folder, explores in ((run, False), (finished[0], True)):  # the fixture's run explores at 0.2
        played = [checkpoint.load(folder / "replay" / f"episode_{i:04d}.pt")["explored"] for i in range(1, 5)]
        assert any(bool(flags.any()) for flags in played) == explores
        assert any(row["explored_fraction"] > 0 for row in rows(folder)) == explores


# ---- CLI -------------------------------------------------------------------------------------


def one_error_line(capsys, needle):
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err


def test_cli_needs_exactly_one_source(tmp_path, capsys):
    assert main(["finetune", "--out", str(tmp_path / "r")]) == 2
    one_error_line(capsys, "exactly one of")
    assert (
        main(["finetune", "--out", str(tmp_path / "r"), "--from", str(tmp_path), "--scratch", "power"]) == 2
    )
    one_error_line(capsys, "exactly one of")


def test_cli_from_a_folder_without_a_model_exits_2(tmp_path, capsys):
    assert main(["finetune", "--out", str(tmp_path / "r"), "--from", str(tmp_path)]) == 2
    one_error_line(capsys, "no model.pt")


@pytest.mark.slow
def test_cli_used_folder_and_missing_checkpoint_exit_2(pretrained, finished, tmp_path, capsys, tiny_config):
    run, _ = finished
    # --from brings the network and the scenario; the user's fields are fine-tuning's
    args = ["finetune", "--from", str(pretrained["power"]), "--preset", "quick",
            *tiny_config.sets("finetune")]
    assert main([*args, "--out", str(run)]) == 2
    one_error_line(capsys, "already holds a run")
    assert main([*args, "--out", str(tmp_path / "empty"), "--resume"]) == 2
    one_error_line(capsys, "no checkpoint")


@pytest.mark.slow
def test_cli_finetune_then_evaluate(pretrained, tmp_path, capsys, tiny_config):
    run = tmp_path / "cli"
    args = ["finetune", "--from", str(pretrained["beam"]), "--out", str(run), "--preset", "quick",
            *tiny_config.sets("finetune")]
    assert main(args) == 0
    assert main(["evaluate", "--run", str(run)]) == 0
    resolved = json.loads((run / "config.json").read_text())["config"]["finetune"]
    assert resolved["lambda_rl"] == 5.0  # the beam scenario's default, read from the pretrained run
    evaluation = json.loads((run / "evaluation.json").read_text())
    assert list(evaluation["methods"]) == ["dt_finetuned_max_gain"]
    summary = json.loads((run / "summary.json").read_text())
    assert evaluation["methods"]["dt_finetuned_max_gain"]["mean_ms"] == pytest.approx(
        summary["final"]["mean_ms"]
    )


@pytest.mark.slow
def test_held_out_study_scores_every_method_on_the_same_episodes(
    pretrained, finished, capsys, monkeypatch, tiny_config):
    import sys
    from pathlib import Path

    script = Path(__file__).parents[1] / "research" / "held_out_episodes.py"
    run, _ = finished
    argv = [str(script), "--seed", "7", "--episodes", "3", "--run", f"pt={pretrained['power']}",
            "--run", f"again={pretrained['power']}", "--run", f"ft={run}", "--baselines", "full_power"]
    monkeypatch.setattr(sys, "argv", argv)
    run_as_main(script)
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    methods = result["methods"]
    assert list(methods) == ["pt", "again", "ft", "full_power"]
    assert methods["again"]["episodes"] == methods["pt"]["episodes"] and methods["pt"]["median_change"] == 0.0
    model, state = load_policy(pretrained["power"] / "model.pt")
    config = tiny_config(**{"evaluation.seed": 7, "evaluation.episodes": 3})
    pooled = evaluate_model(model, config, "power", state["target_return"], "cpu")["mean_ms"]
    assert methods["pt"]["mean_ms"] == pytest.approx(pooled, rel=1e-9)
    assert all(len(row["episodes"]) == 3 for row in methods.values())


@pytest.mark.slow
def test_held_out_study_refuses_an_unfinished_run_before_scoring_any(
    pretrained, tmp_path, capsys, monkeypatch
):
    import runpy
    import sys
    from pathlib import Path

    script = Path(__file__).parents[1] / "research" / "held_out_episodes.py"
    argv = [str(script), "--run", f"pt={pretrained['power']}", "--run", f"unfinished={tmp_path}"]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as stop:
        runpy.run_path(str(script), run_name="__main__")
    assert stop.value.code == 2
    last_line = capsys.readouterr().err.strip().splitlines()[-1]
    expected = f"--run unfinished={tmp_path}: expected NAME=FOLDER of a finished run (with model.pt)"
    assert last_line.endswith(expected)


@pytest.mark.slow
def test_compare_runs_study_draws_and_tabulates_every_run(finished, tmp_path, capsys, monkeypatch):
    import runpy
    import sys
    from pathlib import Path

    script = Path(__file__).parents[1] / "research" / "compare_runs.py"
    run, summary = finished
    figure = tmp_path / "compare.png"
    argv = [str(script), "--out", str(figure), "--window", "2", "--run", f"a={run}", "--run", f"b={run}"]
    monkeypatch.setattr(sys, "argv", argv)
    run_as_main(script)
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert figure.stat().st_size > 0 and list(result["runs"]) == ["a", "b"]
    assert result["runs"]["a"]["last_ms"] == pytest.approx(summary["last"]["mean_ms"])
    assert result["runs"]["a"]["kept_iteration"] is None  # this run keeps the last policy
    # a run stopped early (no summary.json) and a run cut by --max-iterations: no kept policy,
    # the last logged evaluation as the last delay
    stopped = tmp_path / "stopped"
    stopped.mkdir()
    (stopped / "metrics.jsonl").write_text("".join((run / "metrics.jsonl").read_text().splitlines(True)[:2]))
    result = {}
    for extra in (["--max-iterations", "0", "--run", f"cut={run}"], ["--run", f"stopped={stopped}"]):
        monkeypatch.setattr(sys, "argv", [str(script), "--out", str(figure), *extra])
        run_as_main(script)
        result.update(json.loads(capsys.readouterr().out.strip().splitlines()[-1])["runs"])
    first, second = rows(run)[:2]
    assert result["cut"]["kept_ms"] is None and result["cut"]["last_iteration"] == 0
    assert result["cut"]["last_ms"] == pytest.approx(first["eval_mean_delay_ms"])
    assert result["stopped"]["last_iteration"] == second["policy_iteration"]
    assert result["stopped"]["last_ms"] == pytest.approx(second["eval_mean_delay_ms"])
    rolled = runpy.run_path(str(script))["rolling_median"]([3.0, 1.0, None, 5.0], 2)
    assert rolled.tolist() == [3.0, 2.0, 1.0, 5.0]


@pytest.mark.slow
def test_joint_deviation_study_matches_a_rollout_of_its_own(pretrained, capsys, monkeypatch, tiny_config):
    import sys
    from pathlib import Path

    from hodt.models.dt_policy import DecisionTransformerPolicy

    script = Path(__file__).parents[1] / "research" / "joint_deviation.py"
    run, t0s, horizon = pretrained["power"], (2, 6, 10, 14), 4
    argv = [str(script), "--run", str(run), "--slots", ",".join(map(str, t0s)), "--horizon", str(horizon),
            "--episode", "1"]
    monkeypatch.setattr(sys, "argv", argv)
    run_as_main(script)
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["agents"] == len(result["probes"]) > 0
    # the batched copies against one episode played alone: agent i forced to full power from t0
    model, state = load_policy(run / "model.pt")
    probe = result["probes"][0]
    full = model.config.num_actions - 1
    key = ("exploration", 0, 1)
    env = SCENARIOS["power"].make_env(tiny_config(), "exploration", 0, [key], "cpu")
    policy = DecisionTransformerPolicy(model, state["target_return"])
    observation, own, network = env.reset(), 0.0, 0.0
    for t in range(probe["t0"] + horizon):
        action = policy.act(observation)
        if t >= probe["t0"]:
            action[0, probe["agent"]] = full
            policy.played(action)
        step = env.step(action)
        policy.record(step.reward)
        if t >= probe["t0"]:
            own += float(step.reward[0, probe["agent"]])
            network -= float(env.backlog[0].sum())
        observation = step.observation
    assert own == pytest.approx(probe["own"][1], rel=1e-9)
    assert network == pytest.approx(probe["network"][1], rel=1e-9)


def test_fine_tuning_at_moved_conditions_plays_the_moved_network(pretrained, tmp_path, tiny_config):
    run = tmp_path / "moved"
    moved = {"power.rings": "2", "power.traffic.arrival_rate_pps": "30"}
    config = tiny_config(**{"finetune.iterations": 1})
    finetune(config, run, "cpu", pretrained=pretrained["power"], moved=moved)
    saved = json.loads((run / "config.json").read_text())
    power = saved["config"]["power"]
    assert power["rings"] == 2 and power["traffic"]["arrival_rate_pps"] == 30
    assert saved["source"]["moved"] == moved
    (episode,) = (run / "replay").glob("episode_*.pt")
    assert torch.load(episode, weights_only=True)["actions"].shape[-1] == 19  # 19 agents, not 7
    with pytest.raises(UserError, match="power.max_neighbors"):
        finetune(tiny_config(), tmp_path / "x", "cpu", pretrained=pretrained["power"],
                 moved={"power.max_neighbors": "3"})


def test_a_perturbed_teachers_random_actions_are_exploratory_in_the_anchors(tiny_config):
    config = tiny_config()
    dataset = collect(config, SCENARIOS["power"], "itlinq", 3, 0, "cpu", action_noise=0.5)
    episode = functools.partial(make_episode, build_model(config, dataset), critic_view=lambda r: r.float())
    anchors = finetune_module._anchors(dataset, 2, episode)
    best = sorted(np.argsort(-dataset.episode_returns.mean(axis=1), kind="stable")[:2].tolist())
    for n, episode in zip(best, anchors, strict=True):
        replaced = torch.from_numpy(dataset.actions[n] != dataset.labels[n])
        assert replaced.any() and torch.equal(episode.explored, replaced)
        assert torch.equal(episode.actions, torch.from_numpy(dataset.actions[n].astype(np.int64)))


def test_fine_tuning_a_fine_tuned_run_finds_the_dataset_of_its_pretraining(pretrained, finished, tmp_path,
                                                                          tiny_config):
    run, _ = finished
    again = tmp_path / "again"
    summary = finetune(tiny_config(**{"finetune.iterations": 1}), again, "cpu", pretrained=run)
    assert summary["iterations"] == 1
    pretraining = json.loads((pretrained["power"] / "config.json").read_text())
    source = json.loads((again / "config.json").read_text())["source"]
    assert source["pretrained"] == str(run) and "dataset_checksum" in source
    assert pretraining["dataset"]  # the anchors came from the pretraining run's dataset


@pytest.mark.parametrize("damage", ["x\n", "{}\n", "[1, 2]\n"])
def test_a_resume_over_a_damaged_config_json_is_one_line(finished, pretrained, tmp_path, capsys, tiny_config,
                                                         damage):
    run, _ = finished
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    (copy / "config.json").write_text(damage)
    code = main(["finetune", "--from", str(pretrained["power"]), "--out", str(copy), "--resume",
                 *tiny_config.sets("finetune")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "config.json" in err[0] and "damaged" in err[0], err
    assert (copy / "config.json").read_text() == damage  # nothing rewritten


def test_paired_selection_replaces_only_on_a_significant_safe_improvement():
    from types import SimpleNamespace

    from hodt.train.selection import replaces

    f = SimpleNamespace(selection_rule="paired", selection_alpha=0.05, selection_runaway_ratio=1.25)
    rng = np.random.default_rng(0)
    kept_cost = rng.uniform(1e6, 3e6, size=16)
    kept = {"validation_returns": list(-kept_cost), "validation_score": -1.0}
    better = kept_cost * rng.uniform(0.85, 0.95, size=16)
    assert replaces(list(-better), 0.0, kept, f)
    one_runaway = better.copy()
    one_runaway[3] = 1.3 * kept_cost[3]  # better on average, but one episode runs away
    assert not replaces(list(-one_runaway), 0.0, kept, f)
    noise = kept_cost * rng.uniform(0.8, 1.2, size=16)  # no real change: the test does not decide
    log_ratio = np.log(noise / kept_cost)
    p = stats.ttest_1samp(log_ratio, 0.0, alternative="less").pvalue
    assert replaces(list(-noise), 0.0, kept, f) == (p < 0.05) and p > 0.05
    assert not replaces(list(-kept_cost), 0.0, kept, f)  # the same policy: no spread, kept
    assert replaces(list(-better), 0.0, None, f)  # nothing kept yet: the first validated policy
    best = SimpleNamespace(selection_rule="best")
    assert replaces([], -0.5, kept, best) and not replaces([], -1.5, kept, best)


def test_paired_selection_needs_paired_episodes(tiny_config):
    from hodt import config as configuration
    from hodt.errors import UserError

    with pytest.raises(UserError, match="validation_episodes >= 2"):
        configuration.validate(tiny_config(**{"finetune.selection_rule": "paired",
                                              "finetune.validation_episodes": 1}))


@pytest.mark.slow
def test_paired_selection_keeps_what_the_rule_says_on_the_logged_returns(pretrained, tmp_path, tiny_config):
    from hodt.train.selection import replaces

    config = tiny_config(**{"finetune.selection_rule": "paired", "finetune.validation_episodes": 3,
                            "finetune.validate_every": 1, "finetune.iterations": 4,
                            "finetune.selection_alpha": 0.45})
    summary = finetune(config, tmp_path / "run", "cpu", pretrained=pretrained["power"])
    validated = [(m["policy_iteration"], m["validation_returns"]) for m in rows(tmp_path / "run")]
    validated.append((summary["iterations"], summary["last"]["validation_returns"]))
    kept = None
    for iteration, returns in validated:  # the rule replayed on what the run logged
        if replaces(returns, 0.0, kept, config.finetune):
            kept = {"policy_iteration": iteration, "validation_returns": returns}
    assert summary["selected"]["policy_iteration"] == kept["policy_iteration"]
    assert summary["selected"]["validation_returns"] == kept["validation_returns"]


@pytest.mark.parametrize("damage", ["x\n", '{"iteration": 1}\n'])
def test_a_resume_over_damaged_metrics_is_refused(finished, pretrained, tmp_path, tiny_config, damage):
    run, _ = finished
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    (copy / "metrics.jsonl").write_text(damage)
    with pytest.raises(UserError, match=r"metrics.jsonl line 1 .*damaged"):
        finetune(tiny_config(), copy, "cpu", pretrained=pretrained["power"], resume=True)
    assert (copy / "metrics.jsonl").read_text() == damage  # nothing rewritten
