"""The same work on an accelerator gives what it gives on the CPU.

Every piece runs on a second device, ``HODT_TEST_DEVICE`` (default ``cuda``), and is compared with
the CPU. Realizations come from CPU generators, so both devices simulate the same episode, and only
floating-point rounding may differ (TF32 is off). Without the device every test here is skipped;
``HODT_TEST_DEVICE=cpu`` runs their code paths on a machine without a GPU.
"""

from __future__ import annotations

import math
import os

import pytest
import torch

from hodt.baselines.wmmse import wmmse
from hodt.data.dataset import collect, save
from hodt.envs.beam import BeamEnv
from hodt.envs.power import PowerEnv
from hodt.models.decision_transformer import DecisionTransformer, DTConfig, context_start
from hodt.scenarios import SCENARIOS
from hodt.train.finetune import finetune
from hodt.train.pretrain import pretrain

DEVICE = os.environ.get("HODT_TEST_DEVICE", "cuda")


def available(name: str) -> bool:
    kind = torch.device(name).type
    if kind == "cuda":
        return torch.cuda.is_available()
    if kind == "mps":
        return torch.backends.mps.is_available()
    return kind == "cpu"


pytestmark = pytest.mark.skipif(not available(DEVICE), reason=f"no {DEVICE} device")


@pytest.fixture(autouse=True)
def no_tf32():
    matmul, cudnn = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = matmul, cudnn


def play(env, actions):
    """Observations, rewards and packet delays of a fixed action sequence, on the CPU."""
    observation = env.reset()
    seen, rewards = [], []
    for action in actions:
        seen.append(torch.cat([observation.own.flatten(1), observation.neighbors.flatten(1)], 1).cpu())
        step = env.step(action.to(env.device))
        rewards.append(step.reward.cpu())
        observation = step.observation
    delays = env.delays()
    return torch.stack(seen), torch.stack(rewards), delays.delay_s.cpu(), delays.undelivered.cpu()


@pytest.mark.parametrize("scenario", ["power", "beam"])
def test_simulators_agree_with_the_cpu(scenario, tiny_config):
    slots = 40
    config = tiny_config(**{"power.traffic.slots": slots, "beam.traffic.slots": slots})
    make = (lambda device: PowerEnv(config.power, "evaluation", 0, [0, 1], device)) if scenario == "power" \
        else (lambda device: BeamEnv(config.beam, "evaluation", 0, [0, 1], device))
    cpu_env = make("cpu")
    generator = torch.Generator().manual_seed(3)
    actions = torch.randint(0, cpu_env.num_actions, (slots, 2, cpu_env.num_agents), generator=generator)
    expected = play(cpu_env, actions)
    got = play(make(DEVICE), actions)
    for ours, theirs in zip(got[:3], expected[:3], strict=True):
        torch.testing.assert_close(ours, theirs, rtol=1e-6, atol=0)
    assert torch.equal(got[3], expected[3])


def test_wmmse_agrees_with_the_cpu():
    generator = torch.Generator().manual_seed(0)
    gain = torch.rand(16, 7, 7, dtype=torch.float64, generator=generator) * 1e-10
    gain = gain + torch.diag_embed(torch.rand(16, 7, dtype=torch.float64, generator=generator) * 1e-8)
    weights = torch.rand(16, 7, dtype=torch.float64, generator=generator)
    expected = wmmse(gain, weights, 0.2, 1e-14, max_iters=50, tol=0)
    got = wmmse(gain.to(DEVICE), weights.to(DEVICE), 0.2, 1e-14, max_iters=50, tol=0)
    torch.testing.assert_close(got.cpu(), expected, rtol=1e-8, atol=0)


def test_kv_cache_equals_full_context_on_the_device():
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(num_actions=5, own_features=3, shared_features=2, max_neighbors=3,
                                         context=4, max_slots=40, d_model=16, n_layer=2, n_head=2,
                                         dropout=0.0))
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():  # decisive logits: the GPT initialization leaves them nearly tied
        for parameter in model.parameters():
            if parameter.ndim >= 2:
                parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.3)
    model = model.to(DEVICE).eval()
    B, T = 5, 10
    returns = torch.randn(B, T, generator=generator).to(DEVICE)
    x = torch.randn(B, T, model.config.x_dim, generator=generator).to(DEVICE)
    actions = torch.randint(0, model.config.num_actions, (B, T), generator=generator).to(DEVICE)
    slots = torch.arange(T, device=DEVICE).expand(B, -1)
    with torch.no_grad():
        for t in range(T):
            start = context_start(t, model.config.context)
            if t == start:
                cache = model.new_cache()
                step = model.step(cache, returns[:, t], x[:, t], t)
            else:
                step = model.step(cache, returns[:, t], x[:, t], t, previous_action=actions[:, t - 1])
            full = model(returns[:, start:t + 1], x[:, start:t + 1], actions[:, start:t + 1],
                         slots[:, start:t + 1])[:, -1]
            torch.testing.assert_close(step, full, atol=1e-4, rtol=1e-4)


def test_pretraining_and_fine_tuning_run_on_the_device(tmp_path, tiny_config):
    config = tiny_config(**{"pretrain.epochs": 1, "pretrain.warmup_steps": 1, "finetune.iterations": 2,
                            "finetune.lambda_rl_ramp_iterations": 1, "finetune.validation_episodes": 1})
    dataset = tmp_path / "power.h5"
    save(collect(config, SCENARIOS["power"], "wmmse", 2, 0, DEVICE), dataset)
    summary = pretrain(config, dataset, tmp_path / "pretrained", DEVICE)
    assert math.isfinite(summary["final"]["loss"])
    summary = finetune(config, tmp_path / "finetuned", DEVICE, pretrained=tmp_path / "pretrained")
    assert summary["iterations"] == 2 and summary["final"]["delivered"] > 0
    assert (tmp_path / "finetuned" / "model.pt").exists()
