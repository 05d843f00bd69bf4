"""A slow, obviously-correct per-AP reference of the beamforming simulator.

Everything here is plain Python: loops over episodes, APs, interferers and packets, ``float``
arithmetic and ``math``. Only the random numbers come from the package: the layout, mobility and
arrival streams are drawn afresh from the same seeds (``generators`` and ``poisson_arrivals``), in
the same chunk shapes as the simulator, so that the reference sees the identical realization.
The geometry, gains, noise and placement bounds are re-derived here from the config.

Model (paper Sec. III-B, IV-B and docs/model.md, beamforming geometry):

* AP j sits at radius rho = ISD / (2 sin(pi/K)), polar angle phi_j = 2 pi j / K; its boresight
  points at the ring centre (phi_j + pi).
* User k is at (angle from boresight, distance) from AP k. Initial: angle uniform in the band,
  distance uniform in area (sqrt of a uniform in [lo^2, hi^2]). Slot t >= 1: angle += step_deg z0,
  distance += step_m z1, each folded back into its interval (reflecting walk).
* theta_{j->k}: bearing of user k seen from AP j minus AP j's boresight, wrapped to (-180, 180].
* G(b, theta) in dB = peak - 12 ((theta - c_b) / W_b)^2 floored at peak - floor_db, where
  peak = 10 log10(W_s / W_b) and c_b = -W_s/2 + W_b/2 + W_b (b - 1); for |theta| > W_s/2 only the
  floor remains; G(0, .) = 0 (silent).
* Received power P G / d^alpha with P = 1 W; sigma^2 = P G_ref / R^alpha / 10^(SNR_edge/10) with
  G_ref = 1 (omni) or the beam peak.
* An AP whose queue (after this slot's arrivals) is empty is silent whatever it chose.
* C_k = log2(1 + S_k / (sum_{j != k} I_{j->k} + sigma^2)).
* q_t = max(0, q_{t-1} + zeta_t M - C_t W T);
  r_k = |D(k)| u_0 - sum_{i in D(k)} q_i with D(k) = {k, k-1, k+1} (ring order).
* Observation O_k: B direct beam gains, d_{k->k}, backlog, previous (effective) action, previous
  SE, previous aggregate interference (no noise), previous I_{k-1->k}, I_{k+1->k}. Messages of the
  two neighbours [k-1, k+1]: (previous SE, previous action, backlog).
* Delays: an explicit FIFO deque of packets served at the constant rate C W from the slot start.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import torch

from hodt.config import BeamConfig
from hodt.envs.seeding import generators
from hodt.envs.traffic import poisson_arrivals

MOBILITY_CHUNK = 100  # slots of mobility per generator call (must match the simulator's chunking)


def peak_db(config: BeamConfig) -> float:
    return 10.0 * math.log10(config.sector_width_deg / config.beam_width_deg)


def beam_centre_deg(config: BeamConfig, b: int) -> float:
    """Centre of beam b = 1..B from boresight."""
    return -config.sector_width_deg / 2 + config.beam_width_deg / 2 + config.beam_width_deg * (b - 1)


def gain_db(config: BeamConfig, b: int, theta_deg: float) -> float:
    """G(b, theta) in dB for b >= 1."""
    peak = peak_db(config)
    floor = peak - config.sidelobe_floor_db
    if abs(theta_deg) > config.sector_width_deg / 2:
        return floor
    offset = theta_deg - beam_centre_deg(config, b)
    return max(peak - 12.0 * (offset / config.beam_width_deg) ** 2, floor)


def gain(config: BeamConfig, a: int, theta_deg: float) -> float:
    """G(a, theta), linear, relative to omni; 0 when silent."""
    if a == 0:
        return 0.0
    return 10.0 ** (gain_db(config, a, theta_deg) / 10.0)


def noise_w(config: BeamConfig) -> float:
    reference = 1.0 if config.snr_reference == "omni" else 10.0 ** (peak_db(config) / 10.0)
    return reference / config.cell_radius_m**config.pathloss_exponent / 10.0 ** (config.edge_snr_db / 10.0)


def ap_positions(config: BeamConfig) -> list[tuple[float, float, float]]:
    """(x, y, boresight rad) per AP."""
    K = config.aps
    rho = config.inter_site_distance_m / (2.0 * math.sin(math.pi / K))
    out = []
    for j in range(K):
        phi = 2.0 * math.pi * j / K
        out.append((rho * math.cos(phi), rho * math.sin(phi), phi + math.pi))
    return out


def bounds(config: BeamConfig) -> tuple[float, float, float, float]:
    """angle low, angle high (deg), distance low, distance high (m)."""
    R = config.cell_radius_m
    if config.users == "edge_band":
        h = config.band_half_width_deg
        return -h, h, config.band_inner_fraction * R, R
    h = config.sector_width_deg / 2
    return -h, h, min(config.min_distance_m, R), R


def fold(x: float, low: float, high: float) -> float:
    """Reflect x into [low, high]."""
    if high <= low:
        return low
    span = high - low
    y = (x - low) % (2.0 * span)
    if y > span:
        y = 2.0 * span - y
    return low + y


def wrap_deg(angle_rad: float) -> float:
    """An angle in radians as degrees in (-180, 180]."""
    return math.degrees(math.atan2(math.sin(angle_rad), math.cos(angle_rad)))


@dataclass
class Packet:
    arrival_slot: int
    remaining_bits: float


@dataclass
class SlotRecord:
    """One slot; fields indexed [e][k] unless noted."""

    user_angle: list  # deg from own boresight
    user_distance: list  # m from own AP
    user_xy: list  # [e][k] (x, y)
    distance: list  # [e][j][k] AP j -> user k
    theta: list  # [e][j][k] deg from AP j's boresight
    received: list  # [e][j][a][k] P G(a, theta_{j->k}) / d^alpha
    own: list  # [e][k][feature] at the start of the slot
    messages: list  # [e][k][n][3] from neighbours [k-1, k+1]
    backlog: list  # q_{t-1} + zeta_t M
    action: list  # effective action (0 when the queue is empty)
    interference: list  # sum_{j != k} I_{j->k} (no noise)
    per_source: list  # [e][j][k] I_{j->k} realized (j == k: the signal)
    se: list
    queue: list  # q_t
    reward: list


@dataclass
class ReferenceRun:
    slots: list[SlotRecord] = field(default_factory=list)
    delivered: list = field(default_factory=list)  # [e][k] list of (arrival slot, delay s)
    undelivered: list = field(default_factory=list)  # [e] packets (fully or partly) still queued


def initial_users(config: BeamConfig, purpose: str, seed: int, episodes: list[int]):
    """(angles, distances) [e][k] from the layout stream."""
    a_lo, a_hi, d_lo, d_hi = bounds(config)
    angles, distances = [], []
    for generator in generators(purpose, seed, episodes, "layout"):
        u = torch.rand(2, config.aps, generator=generator, dtype=torch.float64).tolist()
        angles.append([a_lo + (a_hi - a_lo) * x for x in u[0]])
        distances.append([math.sqrt(d_lo**2 + (d_hi**2 - d_lo**2) * x) for x in u[1]])
    return angles, distances


class MobilitySteps:
    """Standard-normal steps [e][k][2] per slot, drawn per episode in chunks like the simulator."""

    def __init__(self, config: BeamConfig, purpose: str, seed: int, episodes: list[int]):
        self.gens = generators(purpose, seed, episodes, "mobility")
        self.K = config.aps
        self.chunks: list = []
        self.position = MOBILITY_CHUNK

    def next(self) -> list:
        if self.position == MOBILITY_CHUNK:
            self.chunks = [torch.randn((MOBILITY_CHUNK, self.K, 2), generator=g, dtype=torch.float64).tolist()
                           for g in self.gens]
            self.position = 0
        out = [chunk[self.position] for chunk in self.chunks]
        self.position += 1
        return out


def simulate(config: BeamConfig, purpose: str, seed: int, episodes: list[int], actions,
             angles=None, distances=None) -> ReferenceRun:
    """Run the reference for ``len(actions)`` slots; ``actions[t]`` is an (E, K) integer array.

    ``angles``/``distances`` ([e][k]) override the initial user positions (default: from the seed).
    """
    traffic = config.traffic
    E, K, B = len(episodes), config.aps, config.beams
    A = B + 1
    M, W, T = traffic.packet_bits, traffic.bandwidth_hz, traffic.slot_s
    alpha = config.pathloss_exponent
    sigma2 = noise_w(config)
    a_lo, a_hi, d_lo, d_hi = bounds(config)
    aps = ap_positions(config)
    neighbours = [[(k - 1) % K, (k + 1) % K] for k in range(K)]
    u0 = config.reward_offset_bits

    if angles is None or distances is None:
        angles, distances = initial_users(config, purpose, seed, episodes)
    angles = [list(row) for row in angles]
    distances = [list(row) for row in distances]
    steps = MobilitySteps(config, purpose, seed, episodes)
    arrivals = poisson_arrivals(traffic, K, purpose, seed, list(episodes), torch.device("cpu"))

    queue = [[0.0] * K for _ in range(E)]
    prev_action = [[0] * K for _ in range(E)]
    prev_se = [[0.0] * K for _ in range(E)]
    prev_interference = [[0.0] * K for _ in range(E)]
    prev_per_source = [[[0.0] * K for _ in range(K)] for _ in range(E)]
    fifo = [[deque() for _ in range(K)] for _ in range(E)]
    run = ReferenceRun()
    run.delivered = [[[] for _ in range(K)] for _ in range(E)]

    for t, slot_actions in enumerate(actions):
        chosen = [[int(a) for a in row] for row in torch.as_tensor(slot_actions).tolist()]
        if t > 0:  # the walk moves between slots; slot 0 uses the initial drop
            z = steps.next()
            for e in range(E):
                for k in range(K):
                    angles[e][k] = fold(angles[e][k] + config.step_deg * z[e][k][0], a_lo, a_hi)
                    distances[e][k] = fold(distances[e][k] + config.step_m * z[e][k][1], d_lo, d_hi)
        zeta = arrivals.next().tolist()

        user_xy, distance, theta, received = [], [], [], []
        for e in range(E):
            xy = []
            for k in range(K):
                x, y, bore = aps[k]
                direction = bore + math.radians(angles[e][k])
                r = distances[e][k]
                xy.append((x + r * math.cos(direction), y + r * math.sin(direction)))
            dist_e = [[0.0] * K for _ in range(K)]
            theta_e = [[0.0] * K for _ in range(K)]
            recv_e = [[[0.0] * K for _ in range(A)] for _ in range(K)]
            for j in range(K):
                xj, yj, bore_j = aps[j]
                for k in range(K):
                    dx, dy = xy[k][0] - xj, xy[k][1] - yj
                    dist_e[j][k] = math.hypot(dx, dy)
                    theta_e[j][k] = wrap_deg(math.atan2(dy, dx) - bore_j)
                    for a in range(A):
                        recv_e[j][a][k] = gain(config, a, theta_e[j][k]) / dist_e[j][k] ** alpha
            user_xy.append(xy)
            distance.append(dist_e)
            theta.append(theta_e)
            received.append(recv_e)

        backlog = [[0.0] * K for _ in range(E)]
        for e in range(E):
            for k in range(K):
                count = int(zeta[e][k])
                assert count == zeta[e][k] and count >= 0
                for _ in range(count):
                    fifo[e][k].append(Packet(t, M))
                backlog[e][k] = queue[e][k] + count * M

        own, messages = [], []
        for e in range(E):
            own_e, msg_e = [], []
            for k in range(K):
                features = [gain(config, b, theta[e][k][k]) for b in range(1, B + 1)]
                features += [distance[e][k][k], backlog[e][k], float(prev_action[e][k]), prev_se[e][k],
                             prev_interference[e][k]]
                features += [prev_per_source[e][n][k] for n in neighbours[k]]
                own_e.append(features)
                msg_e.append([[prev_se[e][n], float(prev_action[e][n]), backlog[e][n]]
                              for n in neighbours[k]])
            own.append(own_e)
            messages.append(msg_e)

        action = [[chosen[e][k] if backlog[e][k] > 0 else 0 for k in range(K)] for e in range(E)]
        per_source = [[[0.0] * K for _ in range(K)] for _ in range(E)]
        interference = [[0.0] * K for _ in range(E)]
        se = [[0.0] * K for _ in range(E)]
        new_queue = [[0.0] * K for _ in range(E)]
        for e in range(E):
            for k in range(K):
                total = 0.0
                for j in range(K):
                    per_source[e][j][k] = received[e][j][action[e][j]][k]
                    if j != k:
                        total += per_source[e][j][k]
                interference[e][k] = total
                signal = per_source[e][k][k]
                se[e][k] = math.log2(1.0 + signal / (total + sigma2))
                capacity = se[e][k] * W * T
                new_queue[e][k] = max(0.0, backlog[e][k] - capacity)
                rate = se[e][k] * W
                budget, elapsed = capacity, 0.0
                pending = fifo[e][k]
                while pending and budget > 0.0:
                    head = pending[0]
                    if head.remaining_bits <= budget:
                        budget -= head.remaining_bits
                        elapsed += head.remaining_bits
                        delay = (t - head.arrival_slot) * T + elapsed / rate
                        run.delivered[e][k].append((head.arrival_slot, delay))
                        pending.popleft()
                    else:
                        head.remaining_bits -= budget
                        budget = 0.0
        reward = [
            [(1 + len(neighbours[k])) * u0 - (new_queue[e][k] + sum(new_queue[e][i] for i in neighbours[k]))
             for k in range(K)]
            for e in range(E)
        ]
        run.slots.append(SlotRecord(
            user_angle=[list(r) for r in angles], user_distance=[list(r) for r in distances], user_xy=user_xy,
            distance=distance, theta=theta, received=received, own=own, messages=messages, backlog=backlog,
            action=action, interference=interference, per_source=per_source, se=se, queue=new_queue,
            reward=reward,
        ))
        queue = new_queue
        prev_action, prev_se, prev_interference, prev_per_source = action, se, interference, per_source

    run.undelivered = [sum(len(fifo[e][k]) for k in range(K)) for e in range(E)]
    return run


def close(actual, expected, rtol: float = 1e-9, atol: float = 0.0) -> None:
    """Assert |actual - expected| <= atol + rtol |expected| elementwise (shapes must match).

    A light stand-in for ``torch.testing.assert_close``, whose first call imports
    ``torch.distributed`` (seconds of test time).
    """
    actual = torch.as_tensor(actual, dtype=torch.float64)
    expected = torch.as_tensor(expected, dtype=torch.float64)
    assert actual.shape == expected.shape, f"shape {tuple(actual.shape)} != {tuple(expected.shape)}"
    error = (actual - expected).abs()
    allowed = atol + rtol * expected.abs()
    bad = ~(error <= allowed)
    if bool(bad.any()):
        index = tuple(int(i) for i in torch.nonzero(bad)[0])
        raise AssertionError(
            f"{int(bad.sum())} of {bad.numel()} elements differ; first at {index}: "
            f"{float(actual[index])!r} vs {float(expected[index])!r} (atol={atol}, rtol={rtol})"
        )
