"""The decision transformer: KV-cache = full context, causality, learning, feature scaling.

Everything is tiny (d_model 16, 1-2 layers, context 4) so the whole file runs in a few seconds.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from hodt.baselines.policy import LocalPolicy
from hodt.config import load
from hodt.data.dataset import collect
from hodt.envs.beam import BeamEnv
from hodt.envs.power import PowerEnv
from hodt.models.decision_transformer import (
    DecisionTransformer,
    DTConfig,
    FeatureScaler,
    context_start,
    incremental_linear,
)
from hodt.models.dt_policy import DecisionTransformerPolicy, rollout_threads
from hodt.rollout import rollout
from hodt.scenarios import SCENARIOS


def tiny_model(num_actions=5, own=3, shared=2, neighbors=3, context=4, max_slots=40, n_layer=2,
               seed=0, dropout=0.1) -> DecisionTransformer:
    torch.manual_seed(seed)
    config = DTConfig(num_actions=num_actions, own_features=own, shared_features=shared,
                      max_neighbors=neighbors, context=context, max_slots=max_slots, d_model=16,
                      n_layer=n_layer, n_head=2, dropout=dropout)
    return DecisionTransformer(config)


def sharpen(model: DecisionTransformer, std: float = 0.5, seed: int = 1) -> DecisionTransformer:
    """Re-draw every weight with a larger spread so that outputs depend visibly on every input.

    The GPT initialization (std 0.02) makes logits nearly input-independent and nearly tied; tests
    that compare argmax choices or look for a change in a prediction want decisive outputs.
    """
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in model.parameters():
            if parameter.ndim >= 2:
                parameter.copy_(torch.randn(parameter.shape, generator=generator) * std)
    return model


def random_inputs(model: DecisionTransformer, batch: int, slots: int, seed: int = 0, start: int = 0):
    c = model.config
    generator = torch.Generator().manual_seed(seed)
    returns = torch.randn(batch, slots, generator=generator)
    x = torch.randn(batch, slots, c.x_dim, generator=generator)
    actions = torch.randint(c.num_actions, (batch, slots), generator=generator)
    positions = torch.arange(start, start + slots).expand(batch, -1)
    return returns, x, actions, positions


# --- incremental (KV cache) path = full-context path ------------------------------------------------


def test_context_start_restarts_every_L_slots():
    assert [context_start(t, 4) for t in range(10)] == [0, 0, 0, 0, 4, 4, 4, 4, 8, 8]
    assert context_start(0, 1) == 0 and context_start(7, 1) == 7


@pytest.mark.parametrize("n_layer", [1, 2, 3])
def test_kv_cache_equals_full_context(n_layer):
    model = tiny_model(n_layer=n_layer).eval()
    sharpen(model, std=0.3)
    L, T, B = model.config.context, 15, 3  # restarts at 0, 4, 8, 12: more than two
    returns, x, actions, slots = random_inputs(model, B, T)
    restarts = 0
    cache = None
    with torch.no_grad():
        for t in range(T):
            start = context_start(t, L)
            if t == start:
                cache = model.new_cache()
                restarts += 1
                step_logits = model.step(cache, returns[:, t], x[:, t], t)
            else:
                step_logits = model.step(cache, returns[:, t], x[:, t], t, previous_action=actions[:, t - 1])
            full = model(returns[:, start:t + 1], x[:, start:t + 1], actions[:, start:t + 1],
                         slots[:, start:t + 1])
            assert full.shape == (B, t - start + 1, model.config.num_actions)
            assert step_logits.shape == (B, model.config.num_actions)
            torch.testing.assert_close(step_logits, full[:, -1], atol=1e-5, rtol=0)
            # the cache holds exactly the tokens of the current context: 3 per slot, minus a_t
            assert all(layer.length == 3 * (t - start + 1) - 1 for layer in cache)
    assert restarts > 2


@pytest.mark.parametrize("rows, features, outputs",
                         [(19, 128, 384), (57, 512, 128), (19, 41, 128), (3, 1, 8)])
def test_incremental_linear_is_bitwise_and_follows_weight_changes(rows, features, outputs):
    torch.manual_seed(0)
    layer = torch.nn.Linear(features, outputs)
    x = torch.randn(rows, 1, features)
    with torch.inference_mode():
        assert torch.equal(incremental_linear(layer, x), layer(x))
    optimizer = torch.optim.SGD(layer.parameters(), lr=0.5)
    layer(x).square().sum().backward()
    optimizer.step()  # in place: the transposed copy must be remade
    with torch.inference_mode():
        assert torch.equal(incremental_linear(layer, x), layer(x))
    with torch.no_grad():
        layer.weight.mul_(-1.0)
        assert torch.equal(incremental_linear(layer, x), layer(x))
    # with autograd recording, the gradient reaches the weight
    incremental_linear(layer, x).sum().backward()
    assert layer.weight.grad is not None and layer.weight.grad.abs().sum() > 0
    with torch.inference_mode():  # a layer made under inference mode has no version counter
        inference_layer = torch.nn.Linear(features, outputs)
        assert torch.equal(incremental_linear(inference_layer, x), inference_layer(x))


def test_kv_cache_follows_an_optimizer_step():
    """A rollout after a training step uses the new weights, not the previous rollout's copies."""
    model = tiny_model(n_layer=2).eval()
    sharpen(model, std=0.3)
    returns, x, actions, slots = random_inputs(model, 3, 3)
    with torch.no_grad():
        before = model.step(model.new_cache(), returns[:, 0], x[:, 0], 0)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    model(returns, x, actions, slots).square().sum().backward()
    optimizer.step()
    with torch.no_grad():
        after = model.step(model.new_cache(), returns[:, 0], x[:, 0], 0)
        full = model(returns[:, :1], x[:, :1], actions[:, :1], slots[:, :1])[:, -1]
    assert (after - before).abs().max() > 1.0  # stale weights would leave the logits unchanged
    torch.testing.assert_close(after, full, atol=1e-5, rtol=1e-5)


def tiny_power_env(slots=30, episodes=(0, 1)):
    config = load(overrides={"power.rings": 1, "power.traffic.slots": slots})
    return config, PowerEnv(config.power, "evaluation", 0, list(episodes))


def tiny_beam_env(slots=30, episodes=(0, 1)):
    config = load(overrides={"beam.traffic.slots": slots})
    return config, BeamEnv(config.beam, "evaluation", 0, list(episodes))


def model_for(config, scenario: str, policy: str) -> DecisionTransformer:
    """A sharpened tiny DT whose scaler is fitted on a tiny dataset of the scenario."""
    from hodt.train.pretrain import build_model

    dataset = collect(config, SCENARIOS[scenario], policy, 1, 0, "cpu")
    config = load(overrides={"power.rings": 1, "model.d_model": 16, "model.n_layer": 2,
                             "model.n_head": 2, "model.context": 4})
    return sharpen(build_model(config, dataset), std=0.3)


@pytest.mark.parametrize("scenario", ["power", "beam"])
def test_policy_cache_and_full_recompute_choose_identical_actions(scenario):
    if scenario == "power":
        config, env = tiny_power_env()
        model = model_for(config, "power", "itlinq")
    else:
        config, env = tiny_beam_env()
        model = model_for(config, "beam", "max_gain")
    target = -1e6
    results = {}
    for use_cache in (True, False):
        policy = DecisionTransformerPolicy(model, target, use_cache=use_cache)
        assert isinstance(policy, LocalPolicy)
        results[use_cache] = rollout(env, policy)
    cached, full = results[True], results[False]
    assert cached.actions.shape == (30, 2, env.num_agents)
    assert torch.equal(cached.actions, full.actions)
    assert torch.equal(cached.returns, full.returns)
    assert len(torch.unique(cached.actions)) > 1  # the comparison is not between two constant policies
    # and a second rollout with the same policy object starts afresh (slot 0 resets its state)
    policy = DecisionTransformerPolicy(model, target, use_cache=True)
    first = rollout(env, policy).actions
    assert torch.equal(rollout(env, policy).actions, first)


def test_bfloat16_decisions_are_close_to_float32s_and_float32_is_the_model_itself():
    """The reduced-precision option computes the decisions with a bfloat16 copy of the weights: its
    cached and full-context paths agree, it picks the float32 policy's action on almost every
    agent-slot, and the float32 policy is the trained model itself (the reference path)."""
    config, env = tiny_power_env(episodes=(0, 1, 2, 3))
    model = model_for(config, "power", "itlinq")
    reference = DecisionTransformerPolicy(model, -1e6)
    assert reference.network is model
    played = {}
    for precision, use_cache in (("float32", True), ("bfloat16", True), ("bfloat16", False)):
        policy = DecisionTransformerPolicy(model, -1e6, use_cache=use_cache, precision=precision)
        played[precision, use_cache] = rollout(env, policy).actions
    assert all(p.dtype == torch.float32 for p in model.parameters())  # the trained weights are untouched
    low = played["bfloat16", True]
    agree = (low == played["float32", True]).double().mean().item()
    assert 0.9 < agree < 1.0, agree  # close, and not the float32 path under another name
    assert (low == played["bfloat16", False]).double().mean().item() > 0.9


def test_build_model_records_the_largest_return_to_go_of_its_dataset():
    config, _ = tiny_power_env()
    dataset = collect(config, SCENARIOS["power"], "itlinq", 1, 0, "cpu")
    from hodt.train.pretrain import build_model

    model = build_model(config, dataset)
    assert float(model.scaler.return_ceiling) == float(dataset.returns_to_go.max())


class Conditioning(DecisionTransformerPolicy):
    """Records the target each slot's tokens are conditioned on, before the decision, and the
    rewards received."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.seen, self.rewards = [], []

    def _decide(self, *tensors):
        action = super()._decide(*tensors)
        self.seen.append(self.remaining.clone())
        return action

    def record(self, reward):
        self.rewards.append(reward.double().clone())
        super().record(reward)


@pytest.mark.parametrize("cap", [False, True])
def test_a_capped_target_never_rises_above_the_datas_largest_return_to_go(cap):
    config, env = tiny_power_env()
    model = model_for(config, "power", "itlinq")
    ceiling = float(model.scaler.return_ceiling)
    # a target far above what any dataset episode collects, and rewards that are never positive:
    # the plain decrement asks for ever more than the data ever held
    policy = Conditioning(model, ceiling + 1e9, cap_return=cap)
    played = rollout(env, policy)
    seen = torch.stack(policy.seen)
    if cap:
        assert torch.all(seen == ceiling)
    else:
        assert seen.min() > ceiling
    assert played.actions.shape == (30, 2, env.num_agents)


def test_below_its_ceiling_a_capped_target_is_the_plain_decrement():
    config, env = tiny_power_env()
    model = model_for(config, "power", "itlinq")
    seen = {}
    for cap in (False, True):
        policy = Conditioning(model, float(model.scaler.return_ceiling) - 1e12, cap_return=cap)
        seen[cap] = (rollout(env, policy).actions, torch.stack(policy.seen))
    assert torch.equal(seen[False][0], seen[True][0])
    assert torch.equal(seen[False][1], seen[True][1])
    assert len(torch.unique(seen[True][1])) > 2  # the target moved


@pytest.mark.parametrize("cap", [False, True])
def test_an_extrapolated_target_is_the_lower_of_the_target_and_the_pace_of_the_rewards_so_far(cap):
    config, env = tiny_power_env()
    model = model_for(config, "power", "itlinq")
    slots, ceiling = model.config.max_slots, float(model.scaler.return_ceiling)
    plain = rollout(env, DecisionTransformerPolicy(model, -1e6))
    start = float(plain.returns.sum(0).mean()) / 2  # half a typical episode: both sides of the minimum
    policy = Conditioning(model, start, cap_return=cap, extrapolate_return=True)
    rollout(env, policy)
    seen, rewards = torch.stack(policy.seen), torch.stack(policy.rewards)
    clamp = (lambda v: v.clamp(max=ceiling)) if cap else (lambda v: v)
    target, collected, paced = clamp(torch.full_like(seen[0], start)), torch.zeros_like(seen[0]), 0
    for t in range(slots):
        expected = target if t == 0 else clamp(torch.minimum(target, collected / t * (slots - t)))
        torch.testing.assert_close(seen[t], expected, rtol=1e-12, atol=0.0)
        paced += int((expected < target).sum())
        target, collected = clamp(target - rewards[t]), collected + rewards[t]
    assert 0 < paced < seen.numel()  # the pace and the target each decide some agent-slots


def test_the_policy_of_a_model_config_decodes_and_conditions_as_it_says():
    from hodt.config import ModelConfig

    model = tiny_model()
    model.scaler.return_ceiling.fill_(0.0)
    config = ModelConfig(decoding="hierarchical", silence_threshold=0.3, cap_return_to_go=True,
                         extrapolate_return_to_go=True)
    policy = DecisionTransformerPolicy.for_config(model, -1e6, config, use_cache=False)
    assert (policy.decoding, policy.silence_threshold) == ("hierarchical", 0.3)
    assert policy.ceiling is not None and policy.extrapolate_return and not policy.use_cache


def test_a_model_saved_without_a_return_ceiling_loads_uncapped_and_refuses_a_cap():
    from hodt.errors import UserError

    model = tiny_model()
    old = {k: v for k, v in model.state_dict().items() if k != "scaler.return_ceiling"}
    loaded = tiny_model(seed=3)
    loaded.load_state_dict(old)
    assert torch.isinf(loaded.scaler.return_ceiling)
    DecisionTransformerPolicy(loaded, -1e6)  # uncapped: the paper's rollout
    with pytest.raises(UserError, match="no return ceiling"):
        DecisionTransformerPolicy(loaded, -1e6, cap_return=True)


# --- causal mask --------------------------------------------------------------------------------------


def test_future_tokens_never_change_earlier_predictions_and_past_tokens_do():
    model = sharpen(tiny_model(n_layer=2)).eval()
    B, S = 2, 4
    returns, x, actions, slots = random_inputs(model, B, S, seed=3, start=5)
    with torch.no_grad():
        base = model(returns, x, actions, slots)
        for j in range(S):
            for kind in ("return", "x", "action"):
                r2, x2, a2 = returns.clone(), x.clone(), actions.clone()
                if kind == "return":
                    r2[:, j] += 3.0
                elif kind == "x":
                    x2[:, j] = -x2[:, j] + 1.0
                else:
                    a2[:, j] = (a2[:, j] + 1) % model.config.num_actions
                out = model(r2, x2, a2, slots)
                # R_j and X_j come before the prediction of a_j, a_j after it
                first_affected = j + 1 if kind == "action" else j
                torch.testing.assert_close(out[:, :first_affected], base[:, :first_affected], atol=1e-6,
                                           rtol=0, msg=f"{kind} at slot {j} leaked into earlier slots")
                if first_affected < S:
                    change = (out[:, first_affected:] - base[:, first_affected:]).abs().amax(dim=-1)
                    assert torch.all(change > 1e-4), f"{kind} at slot {j} does not reach later slots"


def test_slot_embedding_is_used():
    """Shifting the absolute slot indices changes the prediction (the learned slot embedding)."""
    model = sharpen(tiny_model()).eval()
    returns, x, actions, slots = random_inputs(model, 2, 4)
    with torch.no_grad():
        assert not torch.allclose(model(returns, x, actions, slots), model(returns, x, actions, slots + 8))


def test_dropout_only_in_training():
    model = tiny_model(dropout=0.5)
    returns, x, actions, slots = random_inputs(model, 2, 4)
    model.eval()
    with torch.no_grad():
        assert torch.equal(model(returns, x, actions, slots), model(returns, x, actions, slots))
        model.train()
        assert not torch.equal(model(returns, x, actions, slots), model(returns, x, actions, slots))


# --- learning ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("num_actions", [3, 9])
def test_memorizes_a_deterministic_rule(num_actions):
    """a_t = bucket of feature 0 of X_t: a tiny model reaches > 95% training accuracy."""
    torch.manual_seed(0)
    model = tiny_model(num_actions=num_actions, n_layer=1, dropout=0.0)
    B, L = 128, model.config.context
    generator = torch.Generator().manual_seed(1)
    returns = torch.randn(B, L, generator=generator)
    x = torch.randn(B, L, model.config.x_dim, generator=generator)
    edges = torch.quantile(x[..., 0].flatten(), torch.linspace(0, 1, num_actions + 1)[1:-1])
    actions = torch.bucketize(x[..., 0].contiguous(), edges)
    assert set(actions.unique().tolist()) == set(range(num_actions))
    slots = torch.arange(L).expand(B, -1) + torch.randint(0, 30, (B, 1), generator=generator)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.0)
    losses = []
    for _ in range(200):
        logits = model(returns, x, actions, slots)
        loss = F.cross_entropy(logits.reshape(-1, num_actions), actions.reshape(-1))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    model.eval()
    with torch.no_grad():
        logits = model(returns, x, actions, slots)
    accuracy = (logits.argmax(-1) == actions).float().mean().item()
    assert logits.shape == (B, L, num_actions)
    assert losses[-1] < 0.5 * losses[0]
    assert accuracy > 0.95, accuracy
    # the incremental path serves the same trained model, for any action count
    cache = model.new_cache()
    with torch.no_grad():
        step = model.step(cache, returns[:, 0], x[:, 0], int(slots[0, 0]))
    assert step.shape == (B, num_actions)


# --- feature scaling -----------------------------------------------------------------------------------


def fitted_scaler(own=3, shared=2, seed=0) -> FeatureScaler:
    generator = torch.Generator().manual_seed(seed)
    scaler = FeatureScaler(own, shared)
    own_values = torch.randn(50, own, generator=generator).exp() * torch.tensor([1e-12, 1e6, 0.1])[:own]
    shared_values = torch.randn(40, shared, generator=generator) * 1e3
    returns = -torch.rand(10, generator=generator) * 1e7
    scaler.fit(own_values, shared_values, returns, returns)
    return scaler


def test_padded_neighbors_contribute_zeros():
    scaler = fitted_scaler()
    generator = torch.Generator().manual_seed(2)
    own = torch.randn(4, 3, generator=generator).abs()
    neighbors = torch.randn(4, 3, 2, generator=generator) * 1e3
    mask = torch.tensor([[True, True, False], [True, False, False], [False, False, False],
                         [True, True, True]])
    out = scaler(own, neighbors, mask)
    assert out.shape == (4, 3 + 3 * (2 + 1))
    shared = out[:, 3:3 + 6].reshape(4, 3, 2)
    assert torch.all(shared[~mask] == 0)
    assert torch.all(shared[mask] != 0)
    assert torch.equal(out[:, -3:], mask.float())  # the mask itself is part of X
    # whatever sits in a padded slot is ignored
    garbage = neighbors.clone()
    garbage[~mask] = 1e9
    assert torch.equal(scaler(own, garbage, mask), out)
    assert torch.isfinite(out).all()


def test_scaler_standardizes_its_training_data():
    generator = torch.Generator().manual_seed(0)
    own = torch.randn(2000, 2, generator=generator).exp() * torch.tensor([1e-12, 1e6])
    shared = torch.randn(2000, 1, generator=generator).exp() * 1e3
    scaler = FeatureScaler(2, 1)
    scaler.fit(own, shared, -torch.full((4,), 5e6), -torch.full((4, 9), 1e6))
    out = scaler(own, shared.reshape(2000, 1, 1), torch.ones(2000, 1, dtype=torch.bool))
    standardized = out[:, :3]  # two own features, then the one shared feature of the one neighbor
    torch.testing.assert_close(standardized.mean(0), torch.zeros(3), atol=1e-4, rtol=0)
    torch.testing.assert_close(standardized.std(0), torch.ones(3), atol=1e-3, rtol=0)
    # the squashing scale is the median non-zero magnitude: the median itself maps to log1p(1)
    torch.testing.assert_close(scaler.own_scale, own.median(0).values, rtol=1e-6, atol=0)
    assert float(scaler.return_scale) == pytest.approx(5e6)
    assert float(scaler.return_ceiling) == -1e6  # the largest return-to-go
    scaled = scaler.returns(torch.tensor([-5e6], dtype=torch.float64))
    torch.testing.assert_close(scaled, torch.tensor([-1.0]))


def test_scaler_statistics_are_buffers_that_survive_state_dict():
    model = tiny_model()
    model.scaler.load_state_dict(fitted_scaler().state_dict())
    names = {name for name, _ in model.named_buffers()}
    for expected in ("scaler.own_scale", "scaler.own_mean", "scaler.own_std", "scaler.shared_scale",
                     "scaler.shared_mean", "scaler.shared_std", "scaler.return_scale",
                     "scaler.return_ceiling"):
        assert expected in names
    assert not any(name.startswith("scaler.") for name, _ in model.named_parameters())  # not trained
    state = model.state_dict()
    fresh = tiny_model(seed=5)
    assert not torch.equal(fresh.scaler.own_scale, model.scaler.own_scale)
    fresh.load_state_dict(state)
    for name, buffer in model.scaler.named_buffers():
        assert torch.equal(getattr(fresh.scaler, name), buffer), name
    own, neighbors = torch.rand(2, 3) * 1e6, torch.rand(2, 3, 2) * 1e3
    mask = torch.tensor([[True, False, False], [True, True, False]])
    assert torch.equal(fresh.scaler(own, neighbors, mask), model.scaler(own, neighbors, mask))


def test_scaler_constant_zero_feature_is_finite():
    scaler = FeatureScaler(2, 1)
    own = torch.stack([torch.zeros(20), torch.rand(20) + 1], dim=-1)
    scaler.fit(own, torch.rand(20, 1) + 1, -torch.ones(3), -torch.ones(3))
    out = scaler(own, torch.rand(20, 1, 1), torch.ones(20, 1, dtype=torch.bool))
    assert torch.isfinite(out).all()


@pytest.mark.filterwarnings(r"ignore:std\(\)")
def test_scaler_without_any_real_neighbor_stays_finite():
    scaler = FeatureScaler(2, 2)
    scaler.fit(torch.rand(20, 2) + 1, torch.zeros(0, 2), -torch.ones(3), -torch.ones(3))
    out = scaler(torch.rand(4, 2) + 1, torch.zeros(4, 3, 2), torch.zeros(4, 3, dtype=torch.bool))
    assert torch.isfinite(out).all()


def test_rollout_threads_limits_a_cpu_rollout_to_one_thread_and_restores():
    original = torch.get_num_threads()
    torch.set_num_threads(2)  # so that "one thread inside" is not true by default
    before = torch.get_num_threads()
    with rollout_threads("cpu"):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(KeyError), rollout_threads(torch.device("cpu")):
        raise KeyError("an error inside still restores")
    assert torch.get_num_threads() == before
    torch.set_num_threads(original)
