"""How one slot's work grows with the network: DT decisions, ideal WMMSE and the simulator, 7 to 1,027 cells.

For each K = 1 + 3 r (r + 1) cells (rings 1, 2, 3, 4, 6, 9, 13, 18: 7, 19, 37, 61, 127, 271, 547, 1027; by
default those K, ``--quick`` only 7 and 19), one episode of a real ``PowerEnv`` (evaluation seed,
full power) is played for L slots (one context of the DT) and timed three ways:

- DT: every ``DecisionTransformerPolicy.act`` of the L slots (features, scaler, the key/value-cached
  step for all K agents batched, argmax), replayed on the recorded observations, as the package
  rolls out (blocks of agents on ``rollout_workers`` threads, one intra-op thread each) and with
  all agents in one block on each ``--threads`` entry's intra-op threads; a repeat's value is the
  mean over the L slots (a context's slots see 0 to 3 L - 1 cached tokens, so the mean is the cost
  per slot of a long rollout). The model is the power ``ModelConfig`` (by default d_model 128, 3
  blocks, 4 heads, L = 20; ``--set model.d_model=64 --set model.n_layer=2`` times another size)
  with PyTorch's default layer initialization and a scaler fitted on the recorded observations;
  timings do not depend on trained weights. It is timed again in the rollout setting with bfloat16
  weights (``model.inference_precision=bfloat16``);
- WMMSE: one ``IdealWMMSE.act`` (the baselines' iterations and tolerance, quantized) on the global
  state of the recorded episode's last slot;
- simulator: the mean ``PowerEnv.step`` over the L slots (channel, queues, rewards, observations;
  the background fading draws show up as waits at chunk boundaries).

Each is repeated ``--repeats`` times; medians are reported. FLOPs per DT slot are the matmuls of the
cached step counted exactly (``slot_flops``: projections and MLPs of every new token, attention of
every new query against every cached key, embeddings and head), against the FLOP/s of this machine's
matmul on the step's widest layer shape (3 K rows x d @ d x 4 d) and on a dense 2048 x 2048 one.
The attention reads every cached key and value at every slot (``cache_bytes``); at this machine's
copy bandwidth (a 256 MiB ``copy_``) that read alone is a floor under the step's time.

Run:  uv run python benchmarks/scaling.py [--quick] [--repeats 5] [--threads 1,2] [--figure F.png]
          [--set model.d_model=64 --set model.n_layer=2]
The last line printed is one JSON object {name, value, unit, reference, ratio}: the DT's ms per
slot at the largest K under the package's rollout setting (``rollout_threads``), against ideal
WMMSE's ms per solve there.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from hodt.baselines.power import FullPower, IdealWMMSE
from hodt.config import load, parse_assignments
from hodt.envs.power import PowerEnv
from hodt.figures import plt, save_figure
from hodt.models.decision_transformer import DecisionTransformer, DTConfig
from hodt.models.dt_policy import (
    MIN_BLOCK_ROWS,
    DecisionTransformerPolicy,
    agent_blocks,
    rollout_threads,
    rollout_workers,
)

CELLS = (7, 19, 37, 61, 127, 271, 547, 1027)
QUICK_CELLS = (7, 19)
SLOT_MS = 20.0


def rings_of(cells: int) -> int:
    rings = 0
    while 1 + 3 * rings * (rings + 1) < cells:
        rings += 1
    if 1 + 3 * rings * (rings + 1) != cells:
        raise SystemExit(f"{cells} cells is no hexagonal network (1 + 3 r (r + 1))")
    return rings


def make_model(config, env: PowerEnv, observations) -> DecisionTransformer:
    """``config.model``'s power DT, PyTorch's default initialization, scaler fitted on ``observations``."""
    m = config.model
    torch.manual_seed(0)
    first = observations[0]
    model = DecisionTransformer(DTConfig(
        num_actions=env.num_actions, own_features=first.own.shape[-1],
        shared_features=first.neighbors.shape[-1], max_neighbors=first.neighbors.shape[-2],
        context=m.context, max_slots=1000, d_model=m.d_model, n_layer=m.n_layer, n_head=m.n_head,
        dropout=m.dropout,
    ))
    for module in model.modules():
        if isinstance(module, (torch.nn.Linear, torch.nn.Embedding)):
            module.reset_parameters()
    own = torch.cat([o.own.reshape(-1, o.own.shape[-1]) for o in observations])
    shared = torch.cat([o.neighbors[o.neighbor_mask] for o in observations])
    returns = torch.tensor([-1e6 * len(observations)])
    model.scaler.fit(own, shared, returns, returns)
    return model.eval()


def record(rings: int, slots: int, overrides: dict):
    """L slots of one full-power episode: the observations, the mean step time, the last state."""
    config = load(overrides={**overrides, "power.rings": rings, "power.traffic.slots": slots + 1})
    env = PowerEnv(config.power, "evaluation", config.evaluation.seed, [0])
    policy = FullPower(env)
    observation = env.reset()
    observations, seconds = [], 0.0
    for _ in range(slots):
        observations.append(observation)
        started = time.perf_counter()
        observation = env.step(policy.act(observation)).observation
        seconds += time.perf_counter() - started
    return config, env, observations, seconds / slots


def time_decisions(model, observations, threads: int | None, precision: str = "float32") -> float:
    """Mean seconds per slot of ``policy.act`` over the recorded slots (``threads`` None: as the
    package rolls out, blocks of agents on ``rollout_workers`` threads; else all agents in one
    block on ``threads`` intra-op threads), computing in ``precision``."""
    policy = DecisionTransformerPolicy(model, -1e6, workers=None if threads is None else 1,
                                       precision=precision)
    total = 0.0
    with rollout_threads("cpu"):
        if threads is not None:
            torch.set_num_threads(threads)
        for observation in observations:
            started = time.perf_counter()
            policy.act(observation)
            total += time.perf_counter() - started
            policy.record(torch.zeros_like(observation.own[..., 0], dtype=torch.float64))
    return total / len(observations)


def cached_tokens(position: int) -> int:
    """Tokens in each layer's cache after slot ``position`` of a context appended its own: R_t and
    X_t, and a_{t-1} except at the context's first slot."""
    return 3 * position + 2


def slot_flops(config: DTConfig, rows: int) -> float:
    """Matmul FLOPs of one cached decision slot for ``rows`` agents, averaged over a context."""
    d, L, A = config.d_model, config.context, config.num_actions
    total = 0
    for position in range(L):
        new = 2 if position == 0 else 3
        keys = cached_tokens(position)
        macs = config.x_dim * d + d * d + d + d * A  # X embedding (two layers), return, head
        for depth in range(config.n_layer):
            queries = 1 if depth == config.n_layer - 1 else new  # the top block: a_t's query only
            # QK and AV of every query against every key (the causal mask's zeros are computed)
            macs += new * 3 * d * d + queries * (9 * d * d + 2 * d * keys)
        total += 2 * macs
    return rows * total / L


def cache_bytes(config: DTConfig, rows: int) -> float:
    """Bytes of cached keys and values the attention reads in one decision slot for ``rows``
    agents (float32), averaged over a context."""
    d, L = config.d_model, config.context
    keys = sum(cached_tokens(position) for position in range(L))
    return rows * config.n_layer * 2 * d * 4 * keys / L


def copy_bandwidth(repeats: int) -> float:
    """Bytes per second moved by ``copy_`` between two 256 MiB float32 tensors (read plus write)."""
    src, dst = torch.randn(64 * 2**20), torch.empty(64 * 2**20)
    dst.copy_(src)
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        dst.copy_(src)
        times.append(time.perf_counter() - started)
    return 2 * src.numel() * 4 / statistics.median(times)


def matmul_flops(m: int, k: int, n: int, repeats: int) -> float:
    a, b = torch.randn(m, k), torch.randn(k, n)
    out = torch.empty(m, n)
    torch.mm(a, b, out=out)
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        torch.mm(a, b, out=out)
        times.append(time.perf_counter() - started)
    return 2 * m * k * n / statistics.median(times)


def block_matmul_flops(blocks: list[slice], k: int, n: int, repeats: int) -> float:
    """FLOP/s of one matmul per block of rows (``blocks``' sizes x k @ k x n), all at once, one
    thread each: the rate the rollout setting's widest layer can reach on those cores."""
    operands = [(torch.randn(b.stop - b.start, k), torch.randn(k, n)) for b in blocks]
    outputs = [torch.empty(a.shape[0], n) for a, _ in operands]
    with ThreadPoolExecutor(len(blocks), initializer=torch.set_num_threads, initargs=(1,)) as pool:
        def run(i):
            for _ in range(repeats):
                torch.mm(*operands[i], out=outputs[i])
        list(pool.map(run, range(len(blocks))))
        started = time.perf_counter()
        list(pool.map(run, range(len(blocks))))
        seconds = time.perf_counter() - started
    return 2 * repeats * sum(a.shape[0] for a, _ in operands) * k * n / seconds


def measure(cells: int, repeats: int, threads: list[int], overrides: dict) -> dict:
    context = load(overrides=overrides).model.context
    config, env, observations, _ = record(rings_of(cells), context, overrides)
    model = make_model(config, env, observations)
    time_decisions(model, observations, None)  # warm-up
    time_decisions(model, observations, None, "bfloat16")
    dt = {t: [] for t in ["package", *threads, "bfloat16"]}
    wmmse, steps = [], []
    solver, state = IdealWMMSE(env, config.baselines), env.global_state()
    for _ in range(repeats):
        for t in dt:
            if t == "bfloat16":  # model.inference_precision=bfloat16, in the rollout setting
                dt[t].append(time_decisions(model, observations, None, "bfloat16"))
            else:
                dt[t].append(time_decisions(model, observations, None if t == "package" else t))
        started = time.perf_counter()
        solver.act(state)
        wmmse.append(time.perf_counter() - started)
        steps.append(record(rings_of(cells), context, overrides)[3])
    ms = {t: 1e3 * statistics.median(v) for t, v in dt.items()}
    return {"cells": cells, "dt_ms": ms, "wmmse_ms": 1e3 * statistics.median(wmmse),
            "step_ms": 1e3 * statistics.median(steps), "flops": slot_flops(model.config, cells),
            "cache_bytes": cache_bytes(model.config, cells)}


def figure(rows: list[dict], threads: list[int], path: Path) -> None:
    cells = [r["cells"] for r in rows]
    fig, (ax, per_agent) = plt.subplots(1, 2, figsize=(11, 4.4))
    for t in ["package", *threads]:
        label = "DT, rollout setting (blocks)" if t == "package" else f"DT, one block, {t} thread(s)"
        ax.loglog(cells, [r["dt_ms"][t] for r in rows], "o-", label=label)
        per_agent.semilogx(cells, [1e3 * r["dt_ms"][t] / r["cells"] for r in rows], "o-", label=label)
    ax.loglog(cells, [r["wmmse_ms"] for r in rows], "s--", label="ideal WMMSE solve")
    ax.loglog(cells, [r["step_ms"] for r in rows], "^:", label="simulator step")
    ax.axhline(SLOT_MS, color="gray", linewidth=0.8, label="slot (20 ms)")
    ax.set(xlabel="cells K", ylabel="ms per slot", title="one slot's work")
    per_agent.set(xlabel="cells K", ylabel="µs per agent", title="DT decision cost per agent", ylim=(0, None))
    for a in (ax, per_agent):
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help=f"only K in {QUICK_CELLS}, 2 repeats")
    parser.add_argument("--cells", default=None, help="comma-separated K (default: all eight)")
    parser.add_argument("--repeats", type=int, default=None, help="repeats (median; default 5, quick 2)")
    parser.add_argument("--threads", default="1,2", help="thread counts the DT is also timed at")
    parser.add_argument("--figure", type=Path, default=Path("results/benchmarks/scaling.png"))
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="config override, e.g. model.d_model=64 (repeatable)")
    args = parser.parse_args()
    overrides = parse_assignments(args.set)
    m = load(overrides=overrides).model
    default = QUICK_CELLS if args.quick else CELLS
    cells = [int(c) for c in args.cells.split(",")] if args.cells else list(default)
    repeats = args.repeats or (2 if args.quick else 5)
    threads = [int(t) for t in args.threads.split(",") if t]
    load_avg = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__} on {torch.backends.cpu.get_cpu_capability()} kernels, "
          f"{torch.get_num_threads()} threads (WMMSE, simulator), load {load_avg:.2f}, "
          f"{os.cpu_count()} CPUs; {repeats} repeats, medians; "
          f"DT d_model {m.d_model}, {m.n_layer} blocks, {m.n_head} heads, L = {m.context}")
    workers = rollout_workers()
    print(f"DT ms: the rollout setting, agents in blocks of at least {MIN_BLOCK_ROWS} on up to {workers} "
          f"worker thread(s) ({len(agent_blocks(max(cells), workers))} at K = {max(cells)}); "
          f"DT nT ms: one block on n intra-op threads")
    rows = [measure(k, repeats, threads, overrides) for k in cells]
    header = " ".join(f"{'DT ' + str(t) + 'T ms':>11}" for t in threads)
    print(f"{'K':>5} {'DT ms':>8} {'µs/agent':>9} {header} {'WMMSE ms':>9} {'step ms':>8} {'GFLOP':>6} "
          f"{'GFLOP/s':>8}")
    for r in rows:
        dt = r["dt_ms"]["package"]
        others = " ".join(f"{r['dt_ms'][t]:>11.2f}" for t in threads)
        print(f"{r['cells']:>5} {dt:>8.2f} {1e3 * dt / r['cells']:>9.1f} {others} {r['wmmse_ms']:>9.1f} "
              f"{r['step_ms']:>8.2f} {r['flops'] / 1e9:>6.3f} {r['flops'] / dt / 1e6:>8.1f}")
    largest = rows[-1]
    for r in rows:
        print(f"bfloat16 (model.inference_precision=bfloat16), rollout setting, K = {r['cells']}: "
              f"{r['dt_ms']['bfloat16']:.2f} ms, {r['dt_ms']['bfloat16'] / r['dt_ms']['package']:.2f}x "
              "float32's time")
    for t in ["package", *threads]:
        per_agent = [r["dt_ms"][t] / r["cells"] for r in rows if r["cells"] >= 127]
        if per_agent:
            mean = statistics.fmean(per_agent)
            setting = "rollout setting" if t == "package" else f"one block, {t} thread(s)"
            print(f"per-agent cost from 127 cells up, {setting}: {1e3 * min(per_agent):.1f} to "
                  f"{1e3 * max(per_agent):.1f} µs, "
                  f"within {100 * max(abs(v / mean - 1) for v in per_agent):.0f}% of their mean")
    blocks = agent_blocks(largest["cells"], workers)
    for t in sorted({*threads, len(blocks)}):
        torch.set_num_threads(t)
        layer = matmul_flops(3 * largest["cells"], m.d_model, 4 * m.d_model, 3 * repeats)
        dense = matmul_flops(2048, 2048, 2048, repeats)
        bandwidth = copy_bandwidth(repeats)
        if t in threads:
            print_rate(f"{t} thread(s)", largest, m, largest["dt_ms"][t] / 1e3, layer, dense, bandwidth)
        if t == len(blocks):
            tokens = [slice(3 * b.start, 3 * b.stop) for b in blocks]  # each block's 3 new tokens per agent
            layer = block_matmul_flops(tokens, m.d_model, 4 * m.d_model, 3 * repeats)
            print_rate(f"rollout setting ({t} block(s) on {t} core(s))", largest, m,
                       largest["dt_ms"]["package"] / 1e3, layer, dense, bandwidth)
    figure(rows, threads, args.figure)
    print(f"wrote {args.figure}")
    value, reference = largest["dt_ms"]["package"], largest["wmmse_ms"]
    print(json.dumps({"name": f"dt_decision_ms_{largest['cells']}", "value": value, "unit": "ms",
                      "reference": reference, "ratio": reference / value}))


def print_rate(label: str, largest: dict, m, seconds: float, layer: float, dense: float,
               bandwidth: float) -> None:
    """The DT's FLOP/s at the largest K against the matmul rates on the same cores, and the floor:
    its FLOPs at the widest layer's rate plus the cache read at the copy bandwidth."""
    rate = largest["flops"] / seconds
    floor = largest["flops"] / layer + largest["cache_bytes"] / bandwidth
    print(f"{label}, K = {largest['cells']}: DT {rate / 1e9:.1f} GFLOP/s = "
          f"{100 * rate / layer:.0f}% "
          f"of the matmul {3 * largest['cells']} x {m.d_model} @ {m.d_model} x {4 * m.d_model} "
          f"({layer / 1e9:.1f} GFLOP/s), {100 * rate / dense:.0f}% of a dense "
          f"2048^3 ({dense / 1e9:.1f}); cache read {largest['cache_bytes'] / 2**20:.0f} MiB per slot at "
          f"{bandwidth / 1e9:.1f} GB/s copy bandwidth; floor (FLOPs at the layer's rate + cache read) "
          f"{1e3 * floor:.1f} ms against {1e3 * seconds:.1f} measured")


if __name__ == "__main__":
    main()
