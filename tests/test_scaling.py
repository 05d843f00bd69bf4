"""Networks up to 18 rings (1,027 cells): the bound, the fading chunk, the size checks, the FLOP count
of benchmarks/scaling.py, and every power method run on a large network."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from hodt import files
from hodt.baselines.policy import act
from hodt.baselines.power import POWER_METHODS, make_power_policy
from hodt.cli import main
from hodt.config import load
from hodt.envs.power import FADING_CHUNK, PowerEnv, fading_chunk, simulator_bytes
from hodt.errors import UserError
from hodt.models.decision_transformer import DecisionTransformer, DTConfig
from hodt.models.dt_policy import (
    MIN_BLOCK_ROWS,
    DecisionTransformerPolicy,
    agent_blocks,
    rollout_bytes,
    rollout_threads,
    rollout_workers,
)
from hodt.rollout import rollout

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "scaling.py"


def power(rings: int, slots: int = 3):
    return load(overrides={"power.rings": rings, "power.traffic.slots": slots})


def test_rings_go_up_to_18_and_no_further():
    assert power(18).power.num_links == 1027
    with pytest.raises(UserError, match="power.rings"):
        power(19)


def test_fading_chunk_is_50_slots_up_to_409_links_and_bounded_above():
    assert [fading_chunk(k) for k in (1, 19, 217, 409)] == [FADING_CHUNK] * 4
    for links in (410, 547, 1027):
        chunk = fading_chunk(links)
        assert 1 <= chunk < FADING_CHUNK
        assert chunk * links * links * 8 <= 2**26 < (chunk + 1) * links * links * 8


def test_simulator_estimate_grows_with_the_network_and_the_episodes():
    small, large = simulator_bytes(power(2).power, 1), simulator_bytes(power(18).power, 1)
    assert 2**28 < large < 2**30  # 1,027 cells: between 0.25 and 1 GiB per episode
    assert large > 100 * small
    assert simulator_bytes(power(18).power, 8) == 8 * large


def short_of_memory(monkeypatch, available: int = 2**20) -> None:
    monkeypatch.setattr(files, "available_memory", lambda: available)


def test_a_simulator_that_does_not_fit_is_refused_before_it_allocates(monkeypatch):
    short_of_memory(monkeypatch)
    with pytest.raises(UserError, match=r"power simulator of 1027 cells x 2 episode\(s\).*power.rings"):
        PowerEnv(power(18).power, "evaluation", 0, range(2))


def test_the_refusal_names_the_field_that_sizes_it(monkeypatch):
    short_of_memory(monkeypatch, 2**30)
    long = power(1, slots=10**8).power
    with pytest.raises(UserError, match=r"x 1 episode\(s\).*; use a lower power.traffic.slots$"):
        PowerEnv(long, "evaluation", 0, range(1))
    short_of_memory(monkeypatch)
    with pytest.raises(UserError, match=r"use fewer episodes or a lower power.rings$"):
        PowerEnv(power(18).power, "evaluation", 0, range(2))


@pytest.mark.parametrize("command", [["baselines", "power"], ["collect", "power", "--policy", "full_power",
                                                              "--episodes", "1"]])
def test_the_cli_refuses_it_in_one_line_with_exit_2_and_writes_nothing(command, monkeypatch, capsys,
                                                                      tmp_path):
    short_of_memory(monkeypatch)
    out = tmp_path / ("out.h5" if command[0] == "collect" else "out")
    code = main([*command, "--set", "power.rings=18", "--out", str(out)])
    err = capsys.readouterr().err.splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("hodt: error: ") and "1027 cells" in err[0]
    assert not out.exists() and list(tmp_path.iterdir()) == []


def tiny_dt(env: PowerEnv, d_model: int = 16, n_layer: int = 2, context: int = 4) -> DecisionTransformer:
    torch.manual_seed(0)
    return DecisionTransformer(DTConfig(
        num_actions=env.num_actions, own_features=5, shared_features=5, max_neighbors=6, context=context,
        max_slots=64, d_model=d_model, n_layer=n_layer, n_head=2, dropout=0.0)).eval()


def test_a_rollout_that_does_not_fit_is_refused_at_its_first_slot(monkeypatch):
    env = PowerEnv(power(1).power, "evaluation", 0, range(2))
    model = tiny_dt(env)
    observation = env.reset()
    needed = rollout_bytes(model.config, 2 * 7, use_cache=True)
    assert rollout_bytes(model.config, 2 * 7, use_cache=False) > needed
    short_of_memory(monkeypatch, needed - 1)
    with pytest.raises(UserError, match="rollout of 2 x 7 agents"):
        DecisionTransformerPolicy(model, -1e6).act(observation)
    short_of_memory(monkeypatch, needed)
    assert DecisionTransformerPolicy(model, -1e6).act(observation).shape == (2, 7)


def test_agent_blocks_split_rows_evenly_and_never_below_the_minimum():
    assert agent_blocks(2 * MIN_BLOCK_ROWS - 1, 2) == [slice(0, 2 * MIN_BLOCK_ROWS - 1)]
    assert agent_blocks(1027, 2) == [slice(0, 513), slice(513, 1027)]
    assert agent_blocks(1027, 1) == [slice(0, 1027)]
    assert len(agent_blocks(1027, 16)) == 1027 // MIN_BLOCK_ROWS
    assert all(b.stop - b.start >= MIN_BLOCK_ROWS for b in agent_blocks(1027, 16))


def test_a_rollout_splits_over_the_threads_it_replaced():
    before = torch.get_num_threads()
    torch.set_num_threads(3)  # not 1, so that the count replaced and the one set differ
    try:
        with rollout_threads("cpu"):
            assert torch.get_num_threads() == 1 and rollout_workers() == 3
            with rollout_threads("cpu"):
                assert rollout_workers() == 3
        assert rollout_workers() == torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("d_model, n_layer", [(128, 3), (64, 2)])
def test_blocks_of_agents_on_worker_threads_give_the_same_logits_as_one_batch(d_model, n_layer):
    """At the package's model sizes and a row count that splits, every slot's logits are the same
    bits whether the agents are stepped as one batch or as blocks on two threads."""
    config = power(2, slots=7)
    env = PowerEnv(config.power, "evaluation", 0, range(14))  # 266 agent rows: two blocks
    first = env.reset()
    model = DecisionTransformer(DTConfig(
        num_actions=env.num_actions, own_features=first.own.shape[-1],
        shared_features=first.neighbors.shape[-1], max_neighbors=first.neighbors.shape[-2], context=3,
        max_slots=64, d_model=d_model, n_layer=n_layer, n_head=4, dropout=0.0))
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for parameter in model.parameters():
            if parameter.ndim >= 2:
                parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.3)
    model.scaler.fit(first.own, first.neighbors[first.neighbor_mask], torch.tensor([-1e3]),
                     torch.tensor([-1e3]))
    model.eval()
    logits = {}
    for workers in (1, 2):
        policy = DecisionTransformerPolicy(model, -1e3, workers=workers)
        head, logits[workers] = model.step_head, []
        model.step_head = lambda hidden, log=logits[workers], head=head: log.append(head(hidden)) or log[-1]
        try:
            actions = rollout(env, policy).actions
        finally:
            del model.step_head
        assert len(policy.blocks) == workers
    assert len(logits[1]) == 7 and len(torch.unique(actions)) > 1
    for one, two in zip(logits[1], logits[2], strict=True):
        assert torch.equal(one, two)


def load_benchmark():
    spec = importlib.util.spec_from_file_location("scaling_benchmark", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("n_layer, context", [(1, 3), (3, 5)])
def test_the_benchmark_counts_the_flops_the_cached_step_runs(n_layer, context):
    """``slot_flops`` = the matmul FLOPs torch's counter sees over a context of cached steps."""
    benchmark = load_benchmark()
    env = PowerEnv(power(1).power, "evaluation", 0, [0])
    model = tiny_dt(env, d_model=32, n_layer=n_layer, context=context)
    rows = 11
    generator = torch.Generator().manual_seed(0)
    cache, counted = model.new_cache(), 0
    with torch.inference_mode():
        for slot in range(context):
            returns = torch.randn(rows, generator=generator)
            x = torch.randn(rows, model.config.x_dim, generator=generator)
            previous = None if slot == 0 else torch.zeros(rows, dtype=torch.long)
            with FlopCounterMode(display=False) as counter:
                model.step(cache, returns, x, slot, previous)
            counted += counter.get_total_flops()
    assert benchmark.slot_flops(model.config, rows) == pytest.approx(counted / context, rel=1e-12)
    assert [benchmark.rings_of(k) for k in benchmark.CELLS] == [1, 2, 3, 4, 6, 9, 13, 18]


def test_the_benchmark_counts_the_cache_the_attention_reads():
    """``cache_bytes`` = every layer's cached keys and values after each slot's append, in float32."""
    benchmark = load_benchmark()
    env = PowerEnv(power(1).power, "evaluation", 0, [0])
    model = tiny_dt(env, d_model=32, n_layer=2, context=4)
    rows, read = 5, 0
    cache = model.new_cache()
    with torch.inference_mode():
        for slot in range(model.config.context):
            previous = None if slot == 0 else torch.zeros(rows, dtype=torch.long)
            model.step(cache, torch.zeros(rows), torch.zeros(rows, model.config.x_dim), slot, previous)
            read += sum(layer.keys.element_size() * (layer.keys[:, :, : layer.length].numel()
                                                     + layer.values[:, :, : layer.length].numel())
                        for layer in cache)
    assert benchmark.cache_bytes(model.config, rows) == pytest.approx(read / model.config.context, rel=1e-12)


@pytest.mark.parametrize("rings", [4, pytest.param(18, marks=pytest.mark.slow)])
def test_every_power_method_and_the_dt_play_a_large_network(rings):
    config = power(rings)
    env = PowerEnv(config.power, "evaluation", 0, [0])
    K = config.power.num_links
    for name in POWER_METHODS:
        played = rollout(env, make_power_policy(name, env, config.baselines))
        assert played.actions.shape == (3, 1, K)
        assert torch.isfinite(played.delays.delay_s).all() and torch.isfinite(played.returns).all()
    observation = env.reset()
    assert act(make_power_policy("wmmse", env, config.baselines), env, observation).shape == (1, K)
    played = rollout(env, DecisionTransformerPolicy(tiny_dt(env, context=2), -1e6))
    assert played.actions.shape == (3, 1, K) and torch.isfinite(played.returns).all()


def test_scoring_batches_episodes_by_memory_with_the_same_scores(tmp_path):
    """With a small ``evaluation.batch_gib`` the episodes are played a few at a time, and every
    episode, baseline or DT, scores exactly what it scores when all are played together."""
    from hodt import config as configuration
    from hodt.evaluate.scoring import episode_batches, evaluate_model, score_baseline, score_run
    from hodt.models.io import save_policy
    from hodt.scenarios import SCENARIOS

    network = {"power.rings": 2, "power.traffic.slots": 12, "power.traffic.arrival_rate_pps": 40}
    together = load(overrides=network)
    per_episode = simulator_bytes(together.power, 1)
    apart = load(overrides={**network, "evaluation.batch_gib": 2.5 * per_episode / 2**30})
    scenario = SCENARIOS["power"]
    assert episode_batches(together, scenario, 5) == [range(0, 5)]
    assert episode_batches(apart, scenario, 5) == [range(0, 1), range(1, 3), range(3, 5)]
    assert [len(b) for b in episode_batches(apart, scenario, 16)] == [2] * 8
    for name in ("full_power", "wmmse"):
        alone = score_baseline(apart, scenario, name, 3, 5, "cpu", purpose="validation")
        assert alone == score_baseline(together, scenario, name, 3, 5, "cpu", purpose="validation"), name
    env = PowerEnv(together.power, "validation", 3, [0])
    model = tiny_dt(env, context=3)
    save_policy(model, tmp_path / "model.pt", -1e3, "power", "wmmse", together)
    decisions = rollout_bytes(model.config, 19, use_cache=True)
    dt_apart = load(overrides={**network, "evaluation.batch_gib": 2.5 * (per_episode + decisions) / 2**30})
    assert len(episode_batches(dt_apart, scenario, 5, decisions)) == 3
    ours = score_run(tmp_path / "model.pt", dt_apart, 3, 5, "cpu", purpose="validation")
    assert ours == score_run(tmp_path / "model.pt", together, 3, 5, "cpu", purpose="validation")
    # the common evaluation episodes, as `hodt evaluate` and training score them
    five_apart = configuration.override(dt_apart, "evaluation.episodes", 5)
    five = configuration.override(together, "evaluation.episodes", 5)
    assert evaluate_model(model, five_apart, "power", -1e3, "cpu") == \
        evaluate_model(model, five, "power", -1e3, "cpu")


@pytest.mark.parametrize("n_layer", [1, 2, 3])
def test_the_training_memory_check_counts_every_parameter(n_layer):
    from hodt.models.io import parameter_count

    shape = DTConfig(num_actions=7, own_features=5, shared_features=5, max_neighbors=6, context=4,
                     max_slots=64, d_model=32, n_layer=n_layer, n_head=2, dropout=0.0)
    assert parameter_count(shape) == sum(p.numel() for p in DecisionTransformer(shape).parameters())
