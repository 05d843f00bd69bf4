"""Per-slot decision time of the decision-transformer policy: key/value cache vs full recompute.

K = 19 agents (the default 19-cell power-allocation network) act for ``--slots`` slots of a real
``PowerEnv`` episode (``--episodes`` E episodes batched, so E K sequences per decision). Two
policies share one model: ``DecisionTransformerPolicy(use_cache=True)`` feeds each slot's tokens
into a per-layer key/value cache (2 or 3 new tokens per slot); ``use_cache=False`` recomputes the
whole current context (up to 3 L = 60 tokens) every slot, the reference. Both restart their context
every L slots (``context_start``), so they must choose identical actions: the script checks that
before reporting.

The model is the paper-default ``ModelConfig`` (d_model 128, 3 layers, 4 heads, L = 20) with its
feature scaler fitted on a short full-power dataset episode. Its weights are random but drawn with
PyTorch's default layer initialization rather than the GPT one (std 0.02), so that the logits depend
visibly on the inputs: with near-constant, near-tied logits, "identical actions" would check little.

Timed: each ``policy.act`` call (features, scaler, transformer, argmax), not the simulator's step;
the whole-rollout rate is printed too. ``--repeats`` repeats per mode after a warm-up, median.

``--profile`` (CPU) then replays one cached episode's recorded observations (no simulator) under
``torch.profiler`` and splits the decisions' operator time into the linear layers (``addmm``/``mm``,
with their FLOPs from ``FlopCounterMode`` and their achieved rate beside a single-thread (3 E K) x
128 by 128 x 512 product), the attention's batched matmuls (``bmm``/``baddbmm``) and every other
operator.

Run:  uv run python benchmarks/dt_rollout.py [--slots 200 --episodes 1 --repeats 5 --device cpu --profile]
The last line printed is one JSON object {name, value, unit, reference, ratio}.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import time

import torch

from hodt.config import Config, ModelConfig, load
from hodt.data.dataset import collect
from hodt.envs.power import PowerEnv
from hodt.models.decision_transformer import DecisionTransformer, DTConfig
from hodt.models.dt_policy import DecisionTransformerPolicy
from hodt.scenarios import SCENARIOS

FIT_SLOTS = 50


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def with_slots(config: Config, slots: int) -> Config:
    power = dataclasses.replace(config.power, traffic=dataclasses.replace(config.power.traffic, slots=slots))
    return dataclasses.replace(config, power=power)


def make_model(config: Config) -> tuple[DecisionTransformer, float]:
    """A paper-sized DT with a fitted scaler and decisive random weights; and a target return."""
    dataset = collect(with_slots(config, FIT_SLOTS), SCENARIOS["power"], "full_power", 1, 0, "cpu")
    m = ModelConfig()
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(
        num_actions=dataset.num_actions, own_features=dataset.own.shape[-1],
        shared_features=dataset.neighbors.shape[-1], max_neighbors=dataset.neighbors.shape[-2],
        context=m.context, max_slots=max(1000, config.power.traffic.slots), d_model=m.d_model,
        n_layer=m.n_layer, n_head=m.n_head, dropout=m.dropout,
    ))
    for module in model.modules():
        if isinstance(module, (torch.nn.Linear, torch.nn.Embedding)):
            module.reset_parameters()
    N, T, K = dataset.shape
    mask = torch.from_numpy(dataset.neighbor_mask)[:, None].expand(N, T, K, -1)
    shared = torch.from_numpy(dataset.neighbors)[mask]
    model.scaler.fit(torch.from_numpy(dataset.own), shared, torch.from_numpy(dataset.episode_returns),
                     torch.from_numpy(dataset.returns_to_go))
    target = dataset.top_quartile_return() * config.power.traffic.slots / FIT_SLOTS
    return model.eval(), target


def run(env: PowerEnv, model, target: float, use_cache: bool, device) -> tuple[float, float, torch.Tensor]:
    """One episode: (seconds inside policy.act, seconds in all, actions (T, E, K))."""
    policy = DecisionTransformerPolicy(model, target, use_cache=use_cache)
    sync(device)
    started = time.perf_counter()
    observation = env.reset()
    deciding = 0.0
    actions = []
    done = False
    while not done:
        sync(device)
        t0 = time.perf_counter()
        action = policy.act(observation)
        sync(device)
        deciding += time.perf_counter() - t0
        step = env.step(action)
        policy.record(step.reward)
        actions.append(action)
        observation, done = step.observation, step.done
    sync(device)
    return deciding, time.perf_counter() - started, torch.stack(actions).cpu()


LINEAR_OPS = {"aten::addmm", "aten::mm"}
ATTENTION_OPS = {"aten::bmm", "aten::baddbmm"}


def matmul_gflops(rows: int, repeats: int = 200) -> float:
    """Single-thread float32 rate of a (rows x 128) by (128 x 512) product, median of 5."""
    a, b = torch.randn(rows, 128), torch.randn(128, 512)
    rates = []
    for _ in range(5):
        started = time.perf_counter()
        for _ in range(repeats):
            torch.mm(a, b)
        rates.append(2 * rows * 128 * 512 * repeats / (time.perf_counter() - started) / 1e9)
    return statistics.median(rates)


def recorded_episode(env: PowerEnv, model, target: float) -> list[tuple]:
    """One cached episode's inputs to the policy, slot by slot: (own, neighbors, mask, slot, reward)."""
    policy = DecisionTransformerPolicy(model, target)
    observation, done, inputs = env.reset(), False, []
    while not done:
        o = observation
        seen = (o.own.clone(), o.neighbors.clone(), o.neighbor_mask.clone(), o.slot)
        step = env.step(policy.act(observation))
        policy.record(step.reward)
        inputs.append((*seen, step.reward.clone()))
        observation, done = step.observation, step.done
    return inputs


def profile_decisions(env: PowerEnv, model, target: float, slots: int) -> None:
    """The decisions of one recorded episode (no simulator) under the profiler, by kind of operator."""
    from torch.profiler import ProfilerActivity, profile
    from torch.utils.flop_counter import FlopCounterMode

    inputs = recorded_episode(env, model, target)

    def decide_all():
        policy = DecisionTransformerPolicy(model, target)
        for own, neighbors, mask, slot, reward in inputs:
            policy.act_on(own, neighbors, mask, slot)
            policy.record(reward)

    counter = FlopCounterMode(display=False)
    with counter:
        decide_all()
    linear_flops = sum(counter.get_flop_counts()["Global"].get(op, 0)
                       for op in (torch.ops.aten.addmm, torch.ops.aten.mm))
    with profile(activities=[ProfilerActivity.CPU]) as profiler:
        decide_all()
    seconds = {"linear layers": 0.0, "attention matmuls": 0.0, "other operators": 0.0}
    for event in profiler.key_averages():
        kind = ("linear layers" if event.key in LINEAR_OPS else
                "attention matmuls" if event.key in ATTENTION_OPS else "other operators")
        seconds[kind] += event.self_cpu_time_total / 1e6
    total = sum(seconds.values())
    for kind, spent in seconds.items():
        print(f"profile: {kind}: {1e3 * spent / slots:.3f} ms per slot ({100 * spent / total:.0f}%)")
    rows = 3 * env.num_agents * env.num_episodes
    reference = matmul_gflops(rows)
    achieved = linear_flops / seconds["linear layers"] / 1e9
    print(f"profile: the linear layers run at {achieved:.1f} GFLOP/s, {100 * achieved / reference:.0f}% of "
          f"a {rows} x 128 by 128 x 512 product's {reference:.1f}; operator time under the profiler "
          "(which adds its own per-operator cost) without the simulator")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--slots", type=int, default=200, help="slots of the episode")
    parser.add_argument("--episodes", type=int, default=1, help="episodes E, batched")
    parser.add_argument("--repeats", type=int, default=5, help="timed episodes per mode (median reported)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--profile", action="store_true", help="split one cached episode's operator time")
    args = parser.parse_args()
    if min(args.slots, args.episodes, args.repeats) < 1:
        raise SystemExit("--slots, --episodes and --repeats must be >= 1")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False

    config = with_slots(load(), args.slots)
    model, target = make_model(config)
    model = model.to(device)
    env = PowerEnv(config.power, "evaluation", config.evaluation.seed, range(args.episodes), device)
    K, L = env.num_agents, model.config.context
    load_avg = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}, "
          f"load {load_avg:.2f}")
    print(f"PowerEnv K = {K} agents x E = {args.episodes} episodes, {args.slots} slots; DT d_model "
          f"{model.config.d_model}, {model.config.n_layer} layers, context L = {L} slots; target return "
          f"{target:.4g}")

    with torch.no_grad():
        run(env, model, target, True, device)  # warm-up, both paths
        run(env, model, target, False, device)
    rates: dict[bool, list[float]] = {True: [], False: []}
    totals: dict[bool, list[float]] = {True: [], False: []}
    actions: dict[bool, torch.Tensor] = {}
    for r in range(args.repeats):
        for use_cache in (True, False):  # interleaved: slow drifts of the machine hit both alike
            deciding, total, chosen = run(env, model, target, use_cache, device)
            rates[use_cache].append(args.slots / deciding)
            totals[use_cache].append(args.slots / total)
            if use_cache in actions and not torch.equal(actions[use_cache], chosen):
                raise SystemExit(f"use_cache={use_cache} is not deterministic across repeats")
            actions[use_cache] = chosen
            name = "cache" if use_cache else "full "
            print(f"{name} run {r + 1}: {1e3 * deciding / args.slots:.3f} ms/slot deciding, "
                  f"{1e3 * total / args.slots:.3f} ms/slot with the simulator")

    distinct = len(torch.unique(actions[True]))
    agree = (actions[True] == actions[False]).double().mean().item()
    print(f"actions: {actions[True].numel()} decisions, {distinct} distinct actions used; cache and full "
          f"recompute agree on {100 * agree:.2f}%")
    if not torch.equal(actions[True], actions[False]):
        raise SystemExit("the cached and the full-recompute policies chose different actions")

    cached, full = statistics.median(rates[True]), statistics.median(rates[False])
    print(f"cache median: {cached:,.1f} slots/s ({1e3 / cached:.3f} ms per slot for {K * args.episodes} "
          f"agents); rollout with the simulator {statistics.median(totals[True]):,.1f} slots/s")
    print(f"full  median: {full:,.1f} slots/s ({1e3 / full:.3f} ms per slot); rollout with the simulator "
          f"{statistics.median(totals[False]):,.1f} slots/s")
    print(f"speedup of the cache: {cached / full:.2f}x")
    if args.profile and device.type == "cpu":
        profile_decisions(env, model, target, args.slots)
    print(json.dumps({"name": "dt_rollout_decisions", "value": cached, "unit": "slots/s",
                      "reference": full, "ratio": cached / full}))


if __name__ == "__main__":
    main()
