"""Slot-solves per second of the batched WMMSE solver against a naive per-problem Python loop.

Problems come from the real simulator: a ``PowerEnv`` at full power is stepped and its current
gains ``env.gain`` (K x K) and backlogs ``env.backlog`` are collected every few slots; the weights
are the queue weights of ``IdealWMMSE`` (backlog over the largest backlog of the slot), the power
limit the largest power level and the noise the simulator's. ``hodt.baselines.wmmse.wmmse`` solves
the whole batch at once in float64 for exactly ``--iters`` iterations (``tol=0``). The naive
reference, written here, solves one problem at a time with Python loops over links in Python floats,
on a subset of the same problems, and the two must agree.

Run:  uv run python benchmarks/wmmse_speed.py [--problems 256 --iters 100 --repeats 5]
The last line printed is one JSON object {name, value, unit, reference, ratio}.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time

import torch

from hodt.baselines.power import FullPower
from hodt.baselines.wmmse import weighted_sum_rate, wmmse
from hodt.config import PowerConfig
from hodt.envs.power import PowerEnv

SNAPSHOTS, SPACING = 16, 10  # per episode: one problem every SPACING slots, SNAPSHOTS of them


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def collect_problems(count: int):
    """``count`` slot problems (gain (P, K, K), weights (P, K)) from full-power episodes."""
    episodes = math.ceil(count / SNAPSHOTS)
    env = PowerEnv(PowerConfig(), "evaluation", 0, range(episodes))
    policy = FullPower(env)
    observation = env.reset()
    gains, weights = [], []
    for t in range(1, SNAPSHOTS * SPACING + 1):
        observation = env.step(policy.act(observation)).observation
        if t % SPACING == 0:
            backlog = env.backlog
            gains.append(env.gain.clone())
            weights.append(backlog / backlog.amax(dim=1, keepdim=True).clamp(min=1.0))
    gain = torch.stack(gains, dim=1).reshape(-1, env.num_agents, env.num_agents)[:count]
    weight = torch.stack(weights, dim=1).reshape(-1, env.num_agents)[:count]
    return gain, weight, float(env.levels[-1]), env.noise_w


def naive_wmmse(gain: list, weights: list, p_max: float, noise: float, iters: int) -> list:
    """One problem, Python floats, loops over links: the same updates as ``hodt.baselines.wmmse``."""
    K = len(weights)
    tiny = 2.2250738585072014e-308  # float64 tiny, as the batched solver clamps
    direct = [math.sqrt(gain[k][k]) for k in range(K)]
    v_max = math.sqrt(p_max)
    v = [v_max] * K
    for iteration in range(iters + 1):
        received = [0.0] * K
        for k in range(K):
            total = noise
            for j in range(K):
                total += gain[j][k] * v[j] * v[j]
            received[k] = total
        rate = 0.0  # the batched solver evaluates the rate every pass; so does this one
        for k in range(K):
            signal = (direct[k] * v[k]) ** 2
            rate += weights[k] * math.log2(received[k] / (received[k] - signal))
        if iteration == iters:
            break
        u = [direct[k] * v[k] / received[k] for k in range(K)]
        mu = [1.0 / max(1.0 - u[k] * direct[k] * v[k], tiny) for k in range(K)]
        new_v = [0.0] * K
        for k in range(K):
            numerator = weights[k] * mu[k] * u[k] * direct[k]
            if numerator > 0:
                denominator = 0.0
                for j in range(K):
                    denominator += gain[k][j] * weights[j] * mu[j] * u[j] * u[j]
                new_v[k] = min(numerator / max(denominator, tiny), v_max)
        v = new_v
    return [x * x for x in v]


def relative_difference(a: torch.Tensor, b: torch.Tensor) -> float:
    scale = torch.maximum(a.abs(), b.abs())
    diff = torch.where(scale > 0, (a - b).abs() / scale.clamp(min=1e-300), torch.zeros_like(scale))
    return float(diff.max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problems", type=int, default=256, help="batch of slot problems (batched solver)")
    parser.add_argument("--naive-problems", type=int, default=8, help="problems of the naive loop")
    parser.add_argument("--iters", type=int, default=100, help="WMMSE iterations (tol=0: exactly these)")
    parser.add_argument("--repeats", type=int, default=10, help="timed repeats of the batched solver")
    parser.add_argument("--naive-repeats", type=int, default=5, help="timed repeats of the naive loop")
    parser.add_argument("--device", default="cpu", help="device of the batched solver")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.naive_problems > args.problems:
        parser.error("--naive-problems must not exceed --problems")

    device = torch.device(args.device)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}, load {load:.2f}")
    gain, weights, p_max, noise = collect_problems(args.problems)
    P, K = weights.shape
    print(f"{P} problems from the simulator, K = {K} links, {args.iters} iterations, float64")
    gain_d, weights_d = gain.to(device), weights.to(device)

    def solve(g, w):
        sync(device)
        start = time.perf_counter()
        power = wmmse(g, w, p_max, noise, max_iters=args.iters, tol=0.0)
        sync(device)
        return time.perf_counter() - start, power

    solve(gain_d, weights_d)  # warm-up
    fast = []
    for r in range(args.repeats):
        seconds, power = solve(gain_d, weights_d)
        fast.append(P / seconds)
        print(f"batched  {P} problems, run {r + 1}: {seconds * 1e3:.1f} ms, {fast[-1]:,.0f} slot-solves/s")
    n = args.naive_problems
    small_seconds, small_power = solve(gain_d[:n], weights_d[:n])
    small = n / small_seconds

    gain_list, weight_list = gain[:n].tolist(), weights[:n].tolist()
    naive = []
    for r in range(args.naive_repeats):
        start = time.perf_counter()
        naive_power = [naive_wmmse(gain_list[i], weight_list[i], p_max, noise, args.iters) for i in range(n)]
        seconds = time.perf_counter() - start
        naive.append(n / seconds)
        print(f"naive    {n} problems, run {r + 1}: {seconds * 1e3:.1f} ms, {naive[-1]:,.1f} slot-solves/s")

    naive_power = torch.tensor(naive_power, dtype=torch.float64)
    batch_power = power[:n].cpu()
    power_diff = relative_difference(batch_power, naive_power)
    rate_fast = weighted_sum_rate(gain[:n], batch_power, weights[:n], noise)
    rate_naive = weighted_sum_rate(gain[:n], naive_power, weights[:n], noise)
    rate_diff = relative_difference(rate_fast, rate_naive)
    subset_diff = relative_difference(small_power.cpu(), batch_power)
    print(
        f"agreement on {n} problems: max relative power difference {power_diff:.3e}, "
        f"weighted sum-rate {rate_diff:.3e}; batch of {n} vs batch of {P}: {subset_diff:.3e}"
    )
    if power_diff > 1e-6 or rate_diff > 1e-9:
        raise SystemExit("the naive loop disagrees with the batched solver")

    value, ref = statistics.median(fast), statistics.median(naive)
    print(f"batched median: {value:,.0f} slot-solves/s (batch {P})")
    print(f"naive median:   {ref:,.1f} slot-solves/s")
    print(f"batched on the naive subset (one run, batch {n}): {small:,.0f} slot-solves/s")
    print(f"ratio: {value / ref:,.1f}x")
    print(
        json.dumps(
            {
                "name": "wmmse_slot_solves",
                "value": value,
                "unit": "slot-solves/s",
                "reference": ref,
                "ratio": value / ref,
            }
        )
    )


if __name__ == "__main__":
    main()
