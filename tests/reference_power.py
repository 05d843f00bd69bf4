"""A slow, obviously-correct per-link reference of the power-allocation simulator.

Everything here is plain Python: loops over episodes, links and packets, ``float`` arithmetic and
``math.log2``. Only the random numbers come from the package (``fading_innovations`` and
``poisson_arrivals``, drawn afresh from the same seeds), so that the reference sees the identical
realization; the layout (path gains, neighbor lists) is taken from a reset ``PowerEnv``.

Model (paper Sec. III-A and docs/model.md):

* beta_{-1} is the first fading draw; beta_t = rho beta_{t-1} + sqrt(1 - rho^2) e_t, so slot 0 uses
  the second draw. g_{j->k} = alpha_{j->k} |beta_{j->k}|^2.
* p_k = level[a_k] if the queue after this slot's arrivals is non-empty, else 0.
* SINR_k = g_{k->k} p_k / (sum_{j != k} g_{j->k} p_j + sigma^2), C_k = log2(1 + SINR_k).
* q_t = max(0, q_{t-1} + zeta_t M - C_t W T); r_k = -sum_{i in D(k)} q_i with D(k) = {k} + neighbors.
* Delays: an explicit FIFO deque of packets; a packet arrives at t T; in slot t the link serves at
  rate C_t W bits/s from t T until the slot ends or the queue empties; a packet leaves when its
  last bit is served.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import torch

from hodt.config import PowerConfig
from hodt.envs.power import fading_innovations
from hodt.envs.traffic import poisson_arrivals


def bessel_j0(x: float, terms: int = 40) -> float:
    """J0(x) from its power series sum_m (-1)^m (x/2)^(2m) / (m!)^2 (fine for |x| < 10)."""
    total, term = 0.0, 1.0
    for m in range(terms):
        if m > 0:
            term *= -((x / 2.0) ** 2) / (m * m)
        total += term
    return total


def dbm_to_watt(dbm: float) -> float:
    return 10.0 ** ((dbm - 30.0) / 10.0)


def power_levels(config: PowerConfig) -> list[float]:
    """0, then (levels - 1) powers equally spaced in dB from min to max, in W."""
    n = config.power_levels - 1
    if n == 1:
        return [0.0, dbm_to_watt(config.max_power_dbm)]
    step = (config.max_power_dbm - config.min_power_dbm) / (n - 1)
    return [0.0] + [dbm_to_watt(config.min_power_dbm + i * step) for i in range(n)]


@dataclass
class Packet:
    arrival_slot: int
    remaining_bits: float


@dataclass
class Delivered:
    arrival_slot: int
    departure_slot: int
    delay_s: float


@dataclass
class SlotRecord:
    """One slot of one batch; every field is indexed [episode][link] (gain: [episode][j][k])."""

    gain: list
    observation: list  # [e][k][feature] seen at the start of the slot (OWN_FEATURES order)
    backlog: list  # q_{t-1} + zeta_t M
    power: list
    interference: list  # sum_{j != k} g_{j->k} p_j + sigma^2
    se: list
    served: list
    queue: list  # q_t
    reward: list


@dataclass
class ReferenceRun:
    slots: list[SlotRecord] = field(default_factory=list)
    delivered: list = field(default_factory=list)  # [e][k] list of Delivered, in departure order
    undelivered: list = field(default_factory=list)  # [e][k] packets (fully or partly) still queued
    pending_arrivals: list = field(default_factory=list)  # [e][k] arrival slots of those packets
    arrived_packets: list = field(default_factory=list)  # [e][k] total packets that arrived
    rate_bps: list = field(default_factory=list)  # [t][e][k] service rate C_t W

    def sorted_delays(self, e: int, k: int) -> list[float]:
        return sorted(d.delay_s for d in self.delivered[e][k])


def simulate(
    config: PowerConfig,
    path_gain: torch.Tensor,
    neighbor_index: torch.Tensor,
    purpose: str,
    seed: int,
    episodes: list[int],
    actions,
) -> ReferenceRun:
    """Run the reference for ``len(actions)`` slots; ``actions[t]`` is an (E, K) integer array."""
    traffic = config.traffic
    alpha = path_gain.tolist()  # [e][j][k]
    neighbors = [[[j for j in row if j >= 0] for row in ep] for ep in neighbor_index.tolist()]
    E, K = len(alpha), len(alpha[0])
    M, W, T = traffic.packet_bits, traffic.bandwidth_hz, traffic.slot_s
    noise = dbm_to_watt(config.noise_dbm)
    rho = bessel_j0(2.0 * math.pi * config.doppler_hz * T)
    spread = math.sqrt(1.0 - rho * rho)
    levels = power_levels(config)

    fading = fading_innovations(config, purpose, seed, list(episodes), torch.device("cpu"))
    arrivals = poisson_arrivals(traffic, K, purpose, seed, list(episodes), torch.device("cpu"))

    def draw_complex():
        d = fading.next().tolist()  # [e][j][k][re, im]
        return [[[complex(z[0], z[1]) for z in row] for row in ep] for ep in d]

    beta = draw_complex()  # beta_{-1}
    queue = [[0.0] * K for _ in range(E)]
    previous_power = [[0.0] * K for _ in range(E)]
    previous_interference = [[noise] * K for _ in range(E)]
    previous_se = [[0.0] * K for _ in range(E)]
    fifo = [[deque() for _ in range(K)] for _ in range(E)]
    run = ReferenceRun()
    run.delivered = [[[] for _ in range(K)] for _ in range(E)]
    run.arrived_packets = [[0] * K for _ in range(E)]

    for t, slot_actions in enumerate(actions):
        slot_actions = [[int(a) for a in row] for row in torch.as_tensor(slot_actions).tolist()]
        innovation = draw_complex()
        for e in range(E):
            for j in range(K):
                for k in range(K):
                    beta[e][j][k] = rho * beta[e][j][k] + spread * innovation[e][j][k]
        gain = [
            [
                [alpha[e][j][k] * (beta[e][j][k].real ** 2 + beta[e][j][k].imag ** 2) for k in range(K)]
                for j in range(K)
            ]
            for e in range(E)
        ]
        zeta = arrivals.next().tolist()
        backlog = [[0.0] * K for _ in range(E)]
        for e in range(E):
            for k in range(K):
                count = int(zeta[e][k])
                assert count == zeta[e][k] and count >= 0
                run.arrived_packets[e][k] += count
                for _ in range(count):
                    fifo[e][k].append(Packet(t, M))
                backlog[e][k] = queue[e][k] + count * M

        observation = [
            [
                [
                    gain[e][k][k],
                    previous_power[e][k],
                    backlog[e][k],
                    previous_interference[e][k],
                    previous_se[e][k],
                ]
                for k in range(K)
            ]
            for e in range(E)
        ]

        power = [
            [levels[slot_actions[e][k]] if backlog[e][k] > 0 else 0.0 for k in range(K)] for e in range(E)
        ]
        interference = [[0.0] * K for _ in range(E)]
        se = [[0.0] * K for _ in range(E)]
        served = [[0.0] * K for _ in range(E)]
        new_queue = [[0.0] * K for _ in range(E)]
        rates = [[0.0] * K for _ in range(E)]
        for e in range(E):
            for k in range(K):
                total = noise
                for j in range(K):
                    if j != k:
                        total += gain[e][j][k] * power[e][j]
                interference[e][k] = total
                se[e][k] = math.log2(1.0 + gain[e][k][k] * power[e][k] / total)
                capacity = se[e][k] * W * T
                new_queue[e][k] = max(0.0, backlog[e][k] - capacity)
                served[e][k] = min(backlog[e][k], capacity)
                rates[e][k] = se[e][k] * W
                # FIFO service at constant rate C W from the slot start.
                budget = capacity
                elapsed_bits = 0.0  # bits served so far in this slot
                queue_k = fifo[e][k]
                while queue_k and budget > 0.0:
                    head = queue_k[0]
                    if head.remaining_bits <= budget:
                        budget -= head.remaining_bits
                        elapsed_bits += head.remaining_bits
                        delay = (t - head.arrival_slot) * T + elapsed_bits / rates[e][k]
                        run.delivered[e][k].append(Delivered(head.arrival_slot, t, delay))
                        queue_k.popleft()
                    else:
                        head.remaining_bits -= budget
                        budget = 0.0
        reward = [
            [-(new_queue[e][k] + sum(new_queue[e][i] for i in neighbors[e][k])) for k in range(K)]
            for e in range(E)
        ]
        run.slots.append(
            SlotRecord(gain, observation, backlog, power, interference, se, served, new_queue, reward)
        )
        run.rate_bps.append(rates)
        queue = new_queue
        previous_power, previous_interference, previous_se = power, interference, se

    run.undelivered = [[len(fifo[e][k]) for k in range(K)] for e in range(E)]
    run.pending_arrivals = [[[p.arrival_slot for p in fifo[e][k]] for k in range(K)] for e in range(E)]
    return run


def itlinq_reference(gain, backlog, power_w: float, noise_w: float, m_db: float, eta: float,
                     own_snr: bool) -> list[bool]:
    """ITLinQ's schedule of one slot, link by link: ``gain[j][k]`` transmitter j -> receiver k.

    Links in decreasing backlog (ties: the lower index first); link i is on iff its queue is
    non-empty and, for every link j already on, INR_{j->i} <= M SNR_i^eta and
    INR_{i->j} <= M SNR_x^eta, with x = i (``own_snr``, the original paper's test) or x = j.
    """
    K = len(backlog)
    m = 10.0 ** (m_db / 10.0)
    snr = [gain[k][k] * power_w / noise_w for k in range(K)]
    order = sorted(range(K), key=lambda k: (-backlog[k], k))
    on = [False] * K
    for i in order:
        if backlog[i] <= 0:
            continue
        fits = True
        for j in range(K):
            if not on[j]:
                continue
            inr_ji = gain[j][i] * power_w / noise_w
            inr_ij = gain[i][j] * power_w / noise_w
            receiver_snr = snr[i] if own_snr else snr[j]
            if not (inr_ji <= m * snr[i] ** eta and inr_ij <= m * receiver_snr ** eta):
                fits = False
        on[i] = fits
    return on
