"""Agent-slots per second of the batched power-allocation simulator against a plain Python loop.

The batched ``hodt.envs.power.PowerEnv`` runs E episodes x K links for full episodes at full power
(``FullPower`` actions), from ``reset()`` through the last ``step()`` and the exact per-packet delay
accounting of ``env.delays()``; all of it is inside the timed region.

The reference is written here: one episode at a time, Python floats and ``math``, loops over links
and over interferers, a FIFO deque of packets per link for delays. It follows the same physics and
the same random streams (layout, Gauss-Markov Rayleigh fading, Poisson arrivals drawn from the
simulator's seeded generators), builds the same observations and rewards, and is checked against the
batched simulator on its own workload before timing. It runs a smaller workload; both are reported
as agent-slots per second (links x slots x episodes / seconds).

Run:  uv run python benchmarks/env_throughput.py [--episodes 64 --slots 1000 --repeats 5]
The last line printed is one JSON object {name, value, unit, reference, ratio}.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import time
from collections import deque

import torch

from hodt.baselines.power import FullPower
from hodt.config import PowerConfig
from hodt.envs.power import (
    FADING_CHUNK,
    PowerEnv,
    dbm_to_watt,
    drop_users,
    fading_correlation,
    hex_centers,
    power_levels_w,
)
from hodt.envs.seeding import generators
from hodt.envs.traffic import ARRIVAL_CHUNK

PURPOSE, SEED = "evaluation", 0


def with_slots(config: PowerConfig, slots: int) -> PowerConfig:
    return dataclasses.replace(config, traffic=dataclasses.replace(config.traffic, slots=slots))


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# --- the batched simulator --------------------------------------------------------------------------


def run_batched(config: PowerConfig, episodes: int, device: torch.device):
    """One full batched episode at full power, delays included. Returns (seconds, env, delays)."""
    sync(device)
    start = time.perf_counter()
    env = PowerEnv(config, PURPOSE, SEED, range(episodes), device)
    policy = FullPower(env)
    observation = env.reset()
    done = False
    while not done:
        result = env.step(policy.act(observation))
        observation, done = result.observation, result.done
    delays = env.delays()
    sync(device)
    return time.perf_counter() - start, env, delays


# --- the plain Python reference ---------------------------------------------------------------------


def reference_episode(config: PowerConfig, episode: int, slots: int):
    """One episode in Python floats: per link, per interferer, FIFO packet deques for delays.

    Returns per-link packet delays (seconds, in FIFO order), the final backlog (bits) per link, the
    summed reward and the neighbor lists.
    """
    K = config.num_links
    traffic = config.traffic
    M, W, T = traffic.packet_bits, traffic.bandwidth_hz, traffic.slot_s
    noise = float(dbm_to_watt(torch.tensor(config.noise_dbm, dtype=torch.float64)))
    p_full = float(power_levels_w(config)[-1])  # FullPower: the largest level, 0 on empty queues
    rho = fading_correlation(config)
    innovation_scale = math.sqrt(1.0 - rho * rho)

    # Layout: the same seeded draws as the simulator; path loss, neighbors in Python floats.
    layout = generators(PURPOSE, SEED, [episode], "layout")[0]
    ap = hex_centers(config.rings, config.cell_radius_m).tolist()
    offsets = drop_users(config, layout).tolist()
    user = [(ap[k][0] + offsets[k][0], ap[k][1] + offsets[k][1]) for k in range(K)]
    alpha = [[0.0] * K for _ in range(K)]  # alpha[j][k]: AP j -> user k
    for j in range(K):
        for k in range(K):
            d = math.sqrt((ap[j][0] - user[k][0]) ** 2 + (ap[j][1] - user[k][1]) ** 2)
            loss_db = config.pathloss_intercept_db + config.pathloss_slope_db * math.log10(d / 1e3)
            alpha[j][k] = 10.0 ** (-loss_db / 10.0)
    rel = [[alpha[j][i] / alpha[i][i] for i in range(K)] for j in range(K)]  # rel[j][i]
    threshold = 10.0 ** (config.neighbor_threshold_db / 10.0)
    top = []
    for i in range(K):
        candidates = [j for j in range(K) if j != i and (rel[j][i] > threshold or rel[i][j] > threshold)]
        candidates.sort(key=lambda j, i=i: -max(rel[i][j], rel[j][i]))
        top.append(candidates[: config.max_neighbors])
    neighbors = [[j for j in top[i] if i in top[j]] for i in range(K)]  # mutual choices

    # Random streams: the simulator's generators and chunk sizes, consumed in Python lists.
    fading_gen = generators(PURPOSE, SEED, [episode], "fading")[0]
    arrival_gen = generators(PURPOSE, SEED, [episode], "arrivals")[0]
    arrival_mean = torch.full((ARRIVAL_CHUNK, K), traffic.arrival_rate_pps * T, dtype=torch.float64)
    fading_buffer: list = []
    arrival_buffer: list = []

    def next_innovation():
        nonlocal fading_buffer
        if not fading_buffer:
            draw = torch.randn(FADING_CHUNK, K, K, 2, generator=fading_gen).double()  # as the simulator
            fading_buffer = (draw * math.sqrt(0.5)).tolist()[::-1]
        return fading_buffer.pop()

    def next_arrivals():
        nonlocal arrival_buffer
        if not arrival_buffer:
            arrival_buffer = torch.poisson(arrival_mean, generator=arrival_gen).tolist()[::-1]
        return arrival_buffer.pop()

    beta = next_innovation()  # beta_{-1}: beta[j][k] = [re, im]

    def advance_fading():
        e = next_innovation()
        for j in range(K):
            bj, ej = beta[j], e[j]
            for k in range(K):
                b, x = bj[k], ej[k]
                b[0] = rho * b[0] + innovation_scale * x[0]
                b[1] = rho * b[1] + innovation_scale * x[1]

    def channel_gain():
        return [[alpha[j][k] * (beta[j][k][0] ** 2 + beta[j][k][1] ** 2) for k in range(K)] for j in range(K)]

    advance_fading()  # beta_0
    gain = channel_gain()
    prev_power, prev_interference, prev_se = [0.0] * K, [noise] * K, [0.0] * K
    queues = [deque() for _ in range(K)]  # [arrival slot, remaining bits] per packet
    backlog = [0.0] * K
    delays: list[list[float]] = [[] for _ in range(K)]
    total_reward = 0.0

    def arrive(t):
        counts = next_arrivals()
        for k in range(K):
            n = int(counts[k])
            for _ in range(n):
                queues[k].append([t, M])
            backlog[k] += n * M

    def observe():
        own = [(gain[k][k], prev_power[k], backlog[k], prev_interference[k], prev_se[k]) for k in range(K)]
        shared = [[own[j] for j in neighbors[k]] for k in range(K)]
        return own, shared

    arrive(0)
    observe()
    for t in range(slots):
        power = [p_full if backlog[k] > 0 else 0.0 for k in range(K)]
        se = [0.0] * K
        interference = [0.0] * K
        for k in range(K):
            total = noise
            for j in range(K):
                if j != k:
                    total += gain[j][k] * power[j]
            interference[k] = total
            se[k] = math.log2(1.0 + gain[k][k] * power[k] / total)
        for k in range(K):  # FIFO service at se W bit/s for one slot; delays with sub-slot resolution
            rate = se[k] * W
            budget = rate * T
            served = 0.0
            queue = queues[k]
            while queue and served < budget:
                head = queue[0]
                if served + head[1] <= budget:
                    served += head[1]
                    delays[k].append((t - head[0]) * T + served / rate)
                    queue.popleft()
                else:
                    head[1] -= budget - served
                    served = budget
            backlog[k] = backlog[k] - served if queue else 0.0
        for k in range(K):
            total_reward -= backlog[k] + sum(backlog[j] for j in neighbors[k])
        prev_power, prev_interference, prev_se = power, interference, se
        if t + 1 < slots:
            advance_fading()
            gain = channel_gain()
            arrive(t + 1)
            observe()
    return delays, backlog, total_reward, neighbors


def run_reference(config: PowerConfig, episodes: int, slots: int):
    start = time.perf_counter()
    results = [reference_episode(config, e, slots) for e in range(episodes)]
    return time.perf_counter() - start, results


def check_agreement(config: PowerConfig, slots: int) -> None:
    """Episode 0 over ``slots`` slots: the batched simulator and the reference must agree."""
    env = PowerEnv(with_slots(config, slots), PURPOSE, SEED, [0])
    policy = FullPower(env)
    observation, done, batched_reward = env.reset(), False, 0.0
    while not done:
        result = env.step(policy.act(observation))
        observation, done = result.observation, result.done
        batched_reward += float(result.reward.sum())
    batched = env.delays()
    ((ref_delays, ref_backlog, ref_reward, ref_neighbors),) = run_reference(config, 1, slots)[1]
    K = config.num_links
    index, mask = env.neighbor_index[0].tolist(), env.neighbor_mask[0].tolist()
    batched_neighbors = [[j for j, m in zip(index[k], mask[k], strict=True) if m] for k in range(K)]
    worst_delay, count_mismatch = 0.0, 0
    for k in range(K):
        mine = batched.delay_s[batched.link == k].tolist()
        theirs = ref_delays[k]
        count_mismatch += abs(len(mine) - len(theirs))
        for a, b in zip(mine, theirs, strict=False):
            worst_delay = max(worst_delay, abs(a - b))
    backlog = env.backlog[0].tolist()
    worst_backlog = max(abs(a - b) / max(abs(b), 1.0) for a, b in zip(backlog, ref_backlog, strict=True))
    reward_diff = abs(batched_reward - ref_reward) / max(abs(ref_reward), 1.0)
    packets = sum(len(d) for d in ref_delays)
    same_neighbors = "equal" if batched_neighbors == ref_neighbors else "DIFFER"
    print(
        f"check (episode 0, {slots} slots): neighbors {same_neighbors}, {packets} delivered packets, "
        f"count mismatch {count_mismatch}, max |delay diff| {worst_delay:.3e} s, "
        f"max rel backlog diff {worst_backlog:.3e}, rel reward-sum diff {reward_diff:.3e}"
    )
    if (
        batched_neighbors != ref_neighbors
        or count_mismatch
        or worst_delay > 1e-6
        or worst_backlog > 1e-9
        or reward_diff > 1e-9
    ):
        raise SystemExit("the reference loop disagrees with the batched simulator")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=64, help="batched episodes E")
    parser.add_argument("--slots", type=int, default=1000, help="slots per batched episode")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats of the batched run")
    parser.add_argument("--device", default="cpu", help="device of the batched simulator")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--ref-episodes", type=int, default=1, help="episodes of the Python reference")
    parser.add_argument("--ref-slots", type=int, default=1000, help="slots of the Python reference")
    parser.add_argument("--ref-repeats", type=int, default=3, help="timed repeats of the reference")
    args = parser.parse_args()

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    config = PowerConfig()
    K = config.num_links
    device = torch.device(args.device)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}, K = {K} links, "
        f"load {load:.2f}"
    )

    check_agreement(config, args.ref_slots)

    batched_config = with_slots(config, args.slots)
    run_batched(with_slots(config, min(args.slots, 50)), args.episodes, device)  # warm-up
    agent_slots = args.episodes * args.slots * K
    batched = []
    for r in range(args.repeats):
        seconds, _, delays = run_batched(batched_config, args.episodes, device)
        batched.append(agent_slots / seconds)
        print(
            f"batched  E={args.episodes} x {args.slots} slots, run {r + 1}: {seconds:.3f} s, "
            f"{batched[-1]:,.0f} agent-slots/s ({delays.delay_s.numel()} packet delays)"
        )
    small_seconds, _, _ = run_batched(with_slots(config, args.ref_slots), args.ref_episodes, device)
    small = args.ref_episodes * args.ref_slots * K / small_seconds

    reference = []
    ref_agent_slots = args.ref_episodes * args.ref_slots * K
    for r in range(args.ref_repeats):
        seconds, _ = run_reference(config, args.ref_episodes, args.ref_slots)
        reference.append(ref_agent_slots / seconds)
        print(
            f"reference E={args.ref_episodes} x {args.ref_slots} slots, run {r + 1}: {seconds:.3f} s, "
            f"{reference[-1]:,.0f} agent-slots/s"
        )

    value, ref = statistics.median(batched), statistics.median(reference)
    print(f"batched median:   {value:,.0f} agent-slots/s (E={args.episodes}, {args.slots} slots)")
    print(f"reference median: {ref:,.0f} agent-slots/s (E={args.ref_episodes}, {args.ref_slots} slots)")
    print(f"batched on the reference workload (one run): {small:,.0f} agent-slots/s")
    print(f"ratio: {value / ref:,.1f}x")
    print(
        json.dumps(
            {
                "name": "power_env_throughput",
                "value": value,
                "unit": "agent-slots/s",
                "reference": ref,
                "ratio": value / ref,
            }
        )
    )


if __name__ == "__main__":
    main()
