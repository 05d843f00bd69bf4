"""The batched power-allocation simulator against a per-link Python reference, plus its invariants."""

from __future__ import annotations

import math
import os

import pytest
import torch

from hodt.config import load
from hodt.envs.power import FADING_CHUNK, OWN_FEATURES, PowerEnv, fading_innovations, hex_centers
from hodt.envs.seeding import ChunkedDraws, generators
from hodt.envs.traffic import BitQueues, poisson_arrivals
from reference_power import bessel_j0, dbm_to_watt, power_levels, simulate

RTOL = 1e-9


def tiny(**overrides):
    """A 7-link power config with short episodes."""
    values = {"power.rings": 1, "power.traffic.slots": 40}
    values.update(overrides)
    return load(overrides=values).power


def random_actions(slots: int, episodes: int, links: int, levels: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(levels, (slots, episodes, links), generator=generator)


def close(actual, expected, rtol=RTOL, atol=0.0) -> None:
    actual = torch.as_tensor(actual, dtype=torch.float64)
    expected = torch.as_tensor(expected, dtype=torch.float64)
    torch.testing.assert_close(actual, expected, rtol=rtol, atol=atol)


def close_own(actual, expected) -> None:
    """Own-feature vectors (..., 5), each feature at its own scale (gains ~1e-12, backlogs ~1e6)."""
    actual = torch.as_tensor(actual, dtype=torch.float64)
    expected = torch.as_tensor(expected, dtype=torch.float64)
    for f, atol in enumerate((0.0, 0.0, 1e-6, 0.0, 1e-12)):  # OWN_FEATURES order
        close(actual[..., f], expected[..., f], atol=atol)


def delays_by_link(delays, E: int, K: int) -> list[list[list[tuple[int, float]]]]:
    """(arrival slot, delay) pairs per [episode][link], sorted."""
    out = [[[] for _ in range(K)] for _ in range(E)]
    for d, e, k, a in zip(
        delays.delay_s.tolist(),
        delays.episode.tolist(),
        delays.link.tolist(),
        delays.arrival_slot.tolist(),
        strict=True,
    ):
        out[e][k].append((a, d))
    for row in out:
        for pairs in row:
            pairs.sort()
    return out


def run_env(env: PowerEnv, actions: torch.Tensor):
    """Step ``env`` through ``actions``; record what the env exposes before and after each step."""
    records = []
    observation = env.reset()
    for t in range(actions.shape[0]):
        before = {
            "gain": env.gain.clone(),
            "backlog": env.backlog.clone(),
            "own": observation.own.clone(),
            "neighbors": observation.neighbors.clone(),
            "mask": observation.neighbor_mask.clone(),
            "slot": observation.slot,
        }
        step = env.step(actions[t])
        records.append((before, step))
        observation = step.observation
        assert step.done == (t == actions.shape[0] - 1)
    return records


# --- the batched env equals the per-link reference ---------------------------------------------------


@pytest.mark.parametrize("arrival_rate", [25.0, 60.0])
def test_env_matches_reference_step_for_step(arrival_rate):
    config = tiny(**{"power.traffic.arrival_rate_pps": arrival_rate})
    slots, episodes, purpose, seed = config.traffic.slots, [2, 5], "dataset", 11
    env = PowerEnv(config, purpose, seed, episodes)
    E, K = len(episodes), config.num_links
    assert K == 7
    actions = random_actions(slots, E, K, config.power_levels, seed=3)
    records = run_env(env, actions)
    ref = simulate(config, env.path_gain, env.neighbor_index, purpose, seed, episodes, actions)

    for t, ((before, step), slot) in enumerate(zip(records, ref.slots, strict=True)):
        assert before["slot"] == t
        close(before["gain"], slot.gain)
        close(before["backlog"], slot.backlog, atol=1e-6)
        # own features: direct gain, previous power, backlog, previous interference+noise, previous SE
        assert before["own"].shape == (E, K, len(OWN_FEATURES))
        close_own(before["own"], slot.observation)
        # what each neighbor shares is its own feature vector, zero-padded where masked
        index = env.neighbor_index
        for e in range(E):
            for k in range(K):
                for n in range(index.shape[-1]):
                    j = int(index[e, k, n])
                    if before["mask"][e, k, n]:
                        close_own(before["neighbors"][e, k, n], slot.observation[e][j])
                    else:
                        assert j == -1
                        assert torch.all(before["neighbors"][e, k, n] == 0)
        close(step.spectral_efficiency, slot.se, atol=1e-12)
        close(step.served_bits, slot.served, atol=1e-6)
        close(step.reward, slot.reward, atol=1e-6)
    # the end-of-episode queue (no arrivals follow the last slot)
    close(env.backlog, ref.slots[-1].queue, atol=1e-6)

    # traffic actually happened, and links both transmitted and idled
    assert sum(map(sum, ref.arrived_packets)) > 20
    powers = torch.tensor([s.power for s in ref.slots])
    assert (powers > 0).any() and (powers == 0).any()

    delays = env.delays()
    got = delays_by_link(delays, E, K)
    delivered = 0
    for e in range(E):
        for k in range(K):
            expected = sorted((d.arrival_slot, d.delay_s) for d in ref.delivered[e][k])
            assert [a for a, _ in got[e][k]] == [a for a, _ in expected]
            if expected:
                close([d for _, d in got[e][k]], [d for _, d in expected])
                close(sorted(d for _, d in got[e][k]), ref.sorted_delays(e, k))
            delivered += len(expected)
    assert delivered > 10
    assert delays.undelivered.tolist() == [sum(row) for row in ref.undelivered]
    # every undelivered packet at its age when the episode ends, as the reference's queues hold them
    expected_ages = sorted((e, (slots - a) * config.traffic.slot_s) for e in range(E) for k in range(K)
                           for a in ref.pending_arrivals[e][k])
    got_ages = sorted(zip(delays.pending_episode.tolist(), delays.pending_age_s.tolist(), strict=True))
    assert [e for e, _ in got_ages] == [e for e, _ in expected_ages]
    close([a for _, a in got_ages], [a for _, a in expected_ages])


def test_reference_is_self_consistent():
    """The reference's FIFO and its queue recursion agree (guards the reference itself)."""
    config = tiny(**{"power.traffic.arrival_rate_pps": 60.0})
    env = PowerEnv(config, "evaluation", 0, [0])
    env.reset()
    actions = random_actions(config.traffic.slots, 1, config.num_links, config.power_levels, seed=1)
    ref = simulate(config, env.path_gain, env.neighbor_index, "evaluation", 0, [0], actions)
    M = config.traffic.packet_bits
    for k in range(config.num_links):
        arrived = ref.arrived_packets[0][k]
        left = len(ref.delivered[0][k]) + ref.undelivered[0][k]
        assert arrived == left
        served = sum(s.served[0][k] for s in ref.slots)
        assert math.isclose(served + ref.slots[-1].queue[0][k], arrived * M, rel_tol=1e-12)


# --- traffic: conservation and delays ----------------------------------------------------------------


def test_bits_are_conserved_every_slot():
    config = tiny(**{"power.traffic.arrival_rate_pps": 60.0})
    purpose, seed, episodes = "exploration", 5, [0, 1]
    env = PowerEnv(config, purpose, seed, episodes)
    E, K = len(episodes), config.num_links
    arrivals = poisson_arrivals(config.traffic, K, purpose, seed, episodes, torch.device("cpu"))
    M, W, T = config.traffic.packet_bits, config.traffic.bandwidth_hz, config.traffic.slot_s
    actions = random_actions(config.traffic.slots, E, K, config.power_levels, seed=9)
    env.reset()
    arrived = torch.zeros(E, K, dtype=torch.float64)
    served = torch.zeros(E, K, dtype=torch.float64)
    emptied = 0
    for t in range(config.traffic.slots):
        arrived += arrivals.next() * M
        backlog = env.backlog.clone()
        close(arrived, served + backlog, atol=1e-6)
        step = env.step(actions[t])
        capacity = step.spectral_efficiency * W * T
        assert torch.all(step.served_bits >= 0)
        close(step.served_bits, torch.minimum(backlog, capacity), atol=1e-6)
        served += step.served_bits
        emptied += int(((backlog > 0) & (capacity >= backlog)).sum())
    close(arrived, served + env.backlog, atol=1e-6)  # after the last slot: q_T
    assert emptied > 0  # some queues emptied mid-slot: the min() above was exercised


def test_delays_positive_and_bounded_by_service_rate():
    """A packet arriving in slot a and leaving in slot c: delay in ((c - a) T, (c - a + 1) T], and at
    least M / (W max_{a<=t<=c} C_t); at least M / (C_c W) when a == c."""
    config = tiny(**{"power.traffic.arrival_rate_pps": 60.0, "power.traffic.slots": 60})
    env = PowerEnv(config, "evaluation", 3, [0, 1])
    E, K = 2, config.num_links
    actions = random_actions(config.traffic.slots, E, K, config.power_levels, seed=4)
    run_env(env, actions)
    ref = simulate(config, env.path_gain, env.neighbor_index, "evaluation", 3, [0, 1], actions)
    M, T = config.traffic.packet_bits, config.traffic.slot_s
    got = delays_by_link(env.delays(), E, K)
    assert torch.all(env.delays().delay_s > 0)
    checked = same_slot = 0
    for e in range(E):
        for k in range(K):
            expected = sorted(ref.delivered[e][k], key=lambda d: (d.arrival_slot, d.delay_s))
            assert len(expected) == len(got[e][k])
            for (a, delay), packet in zip(got[e][k], expected, strict=True):
                assert a == packet.arrival_slot
                c = packet.departure_slot
                assert delay > 0
                assert (c - a) * T < delay <= (c - a + 1) * T * (1 + 1e-12)
                fastest = max(ref.rate_bps[t][e][k] for t in range(a, c + 1))
                assert delay >= M / fastest * (1 - 1e-12)
                if a == c:
                    assert delay >= M / ref.rate_bps[c][e][k] * (1 - 1e-12)
                    same_slot += 1
                checked += 1
    assert checked > 20 and same_slot > 0


def test_bit_queue_delays_by_hand():
    """Exact sub-slot delays on a hand-worked single link (M = 500 kbit, W = 10 MHz, T = 20 ms)."""
    traffic = load(overrides={"power.traffic.slots": 4}).power.traffic
    q = BitQueues(traffic, 1, 1, torch.device("cpu"))

    def slot(packets, se):
        q.arrive(torch.tensor([[float(packets)]], dtype=torch.float64))
        return float(q.serve(torch.tensor([[se]], dtype=torch.float64)))

    # slot 0: 2 packets, C = 2.4 -> 480 kbit at 24 Mbit/s: packet 1 is 20 kbit short
    assert slot(2, 2.4) == pytest.approx(480e3)
    # slot 1: C = 0.5 -> 5 Mbit/s: packet 1 leaves at 20 ms + 20 kbit / 5 Mbit/s = 24 ms
    assert slot(0, 0.5) == pytest.approx(100e3)
    # slot 2: 1 packet arrives, C = 0 (silent): nothing moves
    assert slot(1, 0.0) == 0.0
    # slot 3: C = 10 -> 100 Mbit/s, 2 Mbit capacity: packet 2 (420 kbit left) leaves at 60 + 4.2 ms,
    # packet 3 at 60 + 4.2 + 5 ms; the queue empties
    assert slot(0, 10.0) == pytest.approx(920e3)
    d = q.delays()
    assert d.arrival_slot.tolist() == [0, 0, 2]
    torch.testing.assert_close(
        d.delay_s, torch.tensor([0.024, 0.0642, 0.0092 + 0.02], dtype=torch.float64), rtol=1e-12, atol=0.0
    )
    assert d.undelivered.tolist() == [0.0]
    # packet 1 left well before M / (C W) of its departure slot (100 ms): that is no invariant
    assert d.delay_s[0] < traffic.packet_bits / (0.5 * traffic.bandwidth_hz)


def test_undelivered_counts_partly_served_packets():
    traffic = load(overrides={"power.traffic.slots": 2}).power.traffic
    q = BitQueues(traffic, 1, 2, torch.device("cpu"))
    q.arrive(torch.tensor([[3.0, 1.0]], dtype=torch.float64))
    q.serve(torch.tensor([[3.0, 0.0]], dtype=torch.float64))  # 600 kbit: packet 1 out, 2 partly
    q.arrive(torch.zeros(1, 2, dtype=torch.float64))
    q.serve(torch.zeros(1, 2, dtype=torch.float64))
    d = q.delays()
    assert d.link.tolist() == [0]
    torch.testing.assert_close(d.delay_s, torch.tensor([500e3 / 30e6], dtype=torch.float64))
    assert d.undelivered.tolist() == [3.0]  # 2 on link 0 (one partly served) + 1 on link 1
    # each undelivered packet counts at its age when the episode ends (2 slots after arriving)
    torch.testing.assert_close(d.pending_age_s, torch.full((3,), 0.04, dtype=torch.float64))
    assert d.pending_episode.tolist() == [0, 0, 0]
    every, episode = d.all_s()
    assert every.numel() == 4 and episode.tolist() == [0, 0, 0, 0]


def test_pending_ages_by_arrival_slot_and_episode():
    """Two episodes, one link: ages of the packets still queued at the end follow their arrival slots."""
    traffic = load(overrides={"power.traffic.slots": 3}).power.traffic
    q = BitQueues(traffic, 2, 1, torch.device("cpu"))
    for packets, se in (([1.0, 0.0], [0.0, 0.0]), ([0.0, 2.0], [5.0, 0.0]), ([1.0, 0.0], [0.0, 0.0])):
        q.arrive(torch.tensor(packets, dtype=torch.float64).reshape(2, 1))
        q.serve(torch.tensor(se, dtype=torch.float64).reshape(2, 1))
    d = q.delays()
    # episode 0: packet of slot 0 leaves in slot 1; the packet of slot 2 is left (age 1 slot)
    # episode 1: both packets of slot 1 are left (age 2 slots each)
    assert d.episode.tolist() == [0] and d.undelivered.tolist() == [1.0, 2.0]
    assert d.pending_episode.tolist() == [0, 1, 1]
    torch.testing.assert_close(d.pending_age_s, torch.tensor([0.02, 0.04, 0.04], dtype=torch.float64))
    picked = d.episodes([1])
    assert picked.delay_s.numel() == 0 and picked.pending_episode.tolist() == [0, 0]
    assert picked.undelivered.tolist() == [2.0]


def test_delays_list_links_in_fifo_order_across_episodes():
    """Rows are (episode, link) in order and each link's packets in arrival order."""
    config = tiny()
    env = PowerEnv(config, "dataset", 3, [0, 1])
    env.reset()
    for actions in random_actions(config.traffic.slots, 2, config.num_links, config.power_levels, seed=5):
        env.step(actions)
    d = env.delays()
    key = d.episode * config.num_links + d.link
    assert torch.all(key[1:] >= key[:-1])
    same = key[1:] == key[:-1]
    assert torch.all(d.arrival_slot[1:][same] >= d.arrival_slot[:-1][same])
    departure = d.arrival_slot.double() * config.traffic.slot_s + d.delay_s
    assert torch.all(departure[1:][same] >= departure[:-1][same])  # FIFO: leave in arrival order


# --- random processes ----------------------------------------------------------------------------------


def test_fading_correlation_constant():
    config = tiny()
    rho = bessel_j0(2 * math.pi * 10.0 * 0.020)
    assert rho == pytest.approx(0.6425, abs=5e-4)
    assert PowerEnv(config).rho == pytest.approx(rho, rel=1e-12)


def test_fading_is_unit_rayleigh_with_lag_one_correlation_rho():
    """|beta|^2 = gain / alpha is Exp(1) and its lag-1 correlation is |rho|^2 (Gauss-Markov CN)."""
    slots, E = 200, 4
    config = tiny(**{"power.traffic.slots": slots, "power.traffic.arrival_rate_pps": 0.0})
    env = PowerEnv(config, "dataset", 1, range(E))
    env.reset()
    K = config.num_links
    zeros = torch.zeros(E, K, dtype=torch.long)
    series = []
    for _ in range(slots):
        series.append(env.gain / env.path_gain)
        env.step(zeros)
    x = torch.stack(series).reshape(slots, -1)  # (T, E K K) independent series
    n = x.numel()
    rho2 = env.rho**2
    # Exp(1) mean; the series are autocorrelated (rho^{2k}), effective n ~ n (1 - rho^2) / (1 + rho^2)
    n_eff = n * (1 - rho2) / (1 + rho2)
    assert abs(float(x.mean()) - 1.0) < 5 / math.sqrt(n_eff)
    assert abs(float(x.var()) - 1.0) < 0.1  # Exp(1) variance
    centred = x - x.mean(dim=0)
    lag1 = float((centred[1:] * centred[:-1]).mean() / (centred * centred).mean())
    # Bartlett: sd(r1) ~ sqrt((1 - phi^2) / n) for an AR(1)-like series; 5 sd
    tolerance = 5 * math.sqrt((1 - rho2**2) / (x.shape[1] * (slots - 1)))
    assert tolerance < 0.04
    assert abs(lag1 - rho2) < tolerance
    lag2 = float((centred[2:] * centred[:-2]).mean() / (centred * centred).mean())
    assert abs(lag2 - rho2**2) < 2 * tolerance


def test_fading_stream_recursion_on_complex_coefficients():
    """The complex beta follows the recursion: its empirical lag-1 correlation is rho."""
    config = tiny()
    draws = fading_innovations(config, "dataset", 0, [0, 1], torch.device("cpu"))
    rho = bessel_j0(2 * math.pi * config.doppler_hz * config.traffic.slot_s)
    first = draws.next()
    assert first.shape == (2, 7, 7, 2) and first.dtype == torch.float64
    beta = torch.view_as_complex(first.contiguous())
    series = [beta]
    for _ in range(300):
        beta = rho * beta + math.sqrt(1 - rho * rho) * torch.view_as_complex(draws.next().contiguous())
        series.append(beta)
    b = torch.stack(series).reshape(len(series), -1)
    n = b.shape[1] * (b.shape[0] - 1)
    corr = (b[1:] * b[:-1].conj()).mean() / (b.abs() ** 2).mean()
    assert abs(corr.real - rho) < 5 * math.sqrt((1 - rho**2) / n)
    assert abs(corr.imag) < 5 * math.sqrt(1 / n)
    assert abs(float((b.abs() ** 2).mean()) - 1.0) < 0.05  # unit variance CN(0, 1)


def test_fading_gains_equal_the_per_slot_recursion_across_chunks():
    """FadingGains (a chunk ahead, in the background) is bit-identical to beta_t updated slot by slot."""
    config = tiny()
    env = PowerEnv(config, "exploration", 2, [0, 1, 2])
    env.reset()
    raw = fading_innovations(config, "exploration", 2, [0, 1, 2], torch.device("cpu"), transform=None)
    rho = env.rho
    spread = math.sqrt(1 - rho * rho) * math.sqrt(0.5)
    beta = raw.next().double() * math.sqrt(0.5)
    gains = [env.previous_gain, env.gain]
    for _ in range(2 * FADING_CHUNK + 3):  # across chunk boundaries
        env._advance_channel()
        gains.append(env.gain)
    for t, gain in enumerate(gains):
        if t:
            beta = beta * rho + spread * raw.next().double()
        expected = env.path_gain * (beta[..., 0] ** 2 + beta[..., 1] ** 2)
        torch.testing.assert_close(gain, expected, rtol=1e-13, atol=0.0)


def test_background_fading_is_bit_identical_to_the_in_place_update_on_the_caller_thread():
    """Bit for bit against the old per-slot update run on the caller's thread, with enough
    episodes that torch splits each update over two intra-op threads."""
    config = tiny()
    episodes = list(range(400))  # 400 x 7 x 7 x 2 = 39,200 entries, above torch's 32,768 grain
    threads = torch.get_num_threads()
    torch.set_num_threads(min(2, os.cpu_count() or 1))
    try:
        env = PowerEnv(config, "dataset", 1, episodes)
        env.reset()
        gains = [env.previous_gain, env.gain]
        for _ in range(FADING_CHUNK + 2):
            env._advance_channel()
            gains.append(env.gain)
        raw = fading_innovations(config, "dataset", 1, episodes, torch.device("cpu"), transform=None)
        spread = math.sqrt(1.0 - env.rho**2) * math.sqrt(0.5)
        beta = raw.next().double() * math.sqrt(0.5)
        for t, gain in enumerate(gains):
            if t:
                beta.mul_(env.rho).add_(raw.next(), alpha=spread)
            real, imaginary = beta[..., 0], beta[..., 1]
            assert torch.equal(gain, env.path_gain * (real * real + imaginary * imaginary))
    finally:
        torch.set_num_threads(threads)


def test_chunked_draws_prefetch_serves_the_synchronous_sequence():
    """Drawing the next chunk in the background changes nothing: same values, in order."""
    gens = generators("dataset", 7, [0, 1], "arrivals")
    draws = ChunkedDraws(gens, lambda g, chunk: torch.rand(chunk, 3, generator=g), 4, torch.device("cpu"),
                         transform=lambda chunk: chunk.cumsum(dim=0))
    served = torch.stack([draws.next() for _ in range(10)])  # (10, 2, 3)
    limited = ChunkedDraws(generators("dataset", 7, [0, 1], "arrivals"),
                           lambda g, chunk: torch.rand(chunk, 3, generator=g), 4, torch.device("cpu"),
                           transform=lambda chunk: chunk.cumsum(dim=0), limit=5)
    served_past_limit = torch.stack([limited.next() for _ in range(10)])  # then drawn on demand
    for e, g in enumerate(generators("dataset", 7, [0, 1], "arrivals")):
        expected = torch.cat([torch.rand(4, 3, generator=g).cumsum(dim=0) for _ in range(3)])[:10]
        assert torch.equal(served[:, e], expected)
        assert torch.equal(served_past_limit[:, e], expected)


def test_poisson_arrivals_mean_and_dispersion():
    traffic = tiny().traffic
    lam = traffic.arrival_rate_pps * traffic.slot_s
    assert lam == pytest.approx(0.5)
    draws = poisson_arrivals(traffic, 7, "evaluation", 0, [0, 1, 2], torch.device("cpu"))
    x = torch.stack([draws.next() for _ in range(4000)])  # (T, E, K): 84,000 counts
    assert torch.all(x == x.round()) and torch.all(x >= 0)
    n = x.numel()
    assert abs(float(x.mean()) - lam) < 5 * math.sqrt(lam / n)
    # Poisson: variance = mean; sd of the sample variance ~ sqrt((lam + 2 lam^2) / n)
    assert abs(float(x.var()) - lam) < 5 * math.sqrt((lam + 2 * lam**2) / n)
    assert abs(float((x == 0).double().mean()) - math.exp(-lam)) < 5 * math.sqrt(0.25 / n)


# --- layout and neighbors -----------------------------------------------------------------------------


def inside_pointy_hexagon(dx: float, dy: float, radius: float) -> bool:
    """Inside the pointy-top hexagon of circumradius R: within the apothem along its 6 edge normals."""
    apothem = math.sqrt(3) / 2 * radius
    return all(
        dx * math.cos(math.radians(a)) + dy * math.sin(math.radians(a)) <= apothem * (1 + 1e-12)
        for a in range(0, 360, 60)
    )


@pytest.mark.parametrize("rings,links", [(1, 7), (2, 19), (3, 37), (4, 61)])
def test_layout_invariants(rings, links):
    config = load(overrides={"power.rings": rings, "power.traffic.slots": 2}).power
    assert config.num_links == links
    env = PowerEnv(config, "evaluation", 0, [0, 1])
    env.reset()
    R = config.cell_radius_m
    assert env.num_agents == links and env.gain.shape == (2, links, links)
    ap = env.ap_xy.tolist()
    assert ap[0] == [0.0, 0.0]
    # a hexagonal grid: nearest APs sqrt(3) R apart, the centre has 6 of them
    distances = [math.dist(a, b) for i, a in enumerate(ap) for b in ap[i + 1 :]]
    assert min(distances) == pytest.approx(math.sqrt(3) * R)
    assert sum(abs(math.dist(ap[0], b) - math.sqrt(3) * R) < 1e-6 for b in ap[1:]) == 6
    assert max(math.dist(ap[0], b) for b in ap) <= rings * math.sqrt(3) * R + 1e-6
    for e in range(2):
        for k in range(links):
            ux, uy = env.user_xy[e, k].tolist()
            dx, dy = ux - ap[k][0], uy - ap[k][1]
            assert inside_pointy_hexagon(dx, dy, R)
            assert math.hypot(dx, dy) >= config.min_distance_m
            # in its own cell, so no other AP is closer
            assert all(math.dist((ux, uy), ap[j]) >= math.hypot(dx, dy) - 1e-9 for j in range(links))
    # path gain alpha_{j->k} = 10^(-(128.1 + 37.6 log10(d_{j,k}/km))/10), AP j to user k
    for e in range(2):
        for j in range(links):
            for k in range(0, links, max(1, links // 7)):
                d = math.dist(ap[j], env.user_xy[e, k].tolist())
                expected = 10 ** (-(128.1 + 37.6 * math.log10(d / 1000)) / 10)
                assert float(env.path_gain[e, j, k]) == pytest.approx(expected, rel=1e-9)


def test_users_uniform_in_their_cell():
    """P(|offset| <= R/2) for a uniform point in the hexagon minus the 35 m disk (0.298)."""
    config = load(overrides={"power.rings": 4, "power.traffic.slots": 2}).power
    env = PowerEnv(config, "dataset", 2, range(20))
    env.reset()
    offsets = (env.user_xy - env.ap_xy).reshape(-1, 2)
    R, r0 = config.cell_radius_m, config.min_distance_m
    n = offsets.shape[0]
    p = (math.pi * (R / 2) ** 2 - math.pi * r0**2) / (3 * math.sqrt(3) / 2 * R**2 - math.pi * r0**2)
    share = float((offsets.norm(dim=-1) <= R / 2).double().mean())
    assert abs(share - p) < 5 * math.sqrt(p * (1 - p) / n)
    # centred: the mean offset is zero (sd of each coordinate of a uniform hexagon point ~ 0.42 R)
    assert float(offsets.mean(dim=0).abs().max()) < 5 * 0.42 * R / math.sqrt(n)


def neighbor_setup(rings, max_neighbors, episodes=6):
    overrides = {"power.rings": rings, "power.traffic.slots": 2, "power.max_neighbors": max_neighbors}
    config = load(overrides=overrides).power
    env = PowerEnv(config, "evaluation", 1, range(episodes))
    env.reset()
    K = config.num_links
    alpha = env.path_gain.tolist()
    threshold = 10 ** (config.neighbor_threshold_db / 10)
    out = []
    for e in range(episodes):
        rel = [[alpha[e][j][i] / alpha[e][i][i] for i in range(K)] for j in range(K)]  # [j][i]
        strength = [[max(rel[i][j], rel[j][i]) for j in range(K)] for i in range(K)]
        lists = [[j for j in env.neighbor_index[e, i].tolist() if j >= 0] for i in range(K)]
        # candidates: coupled above the threshold in either direction, strongest first
        candidates = [
            sorted(
                (j for j in range(K) if j != i and (rel[j][i] > threshold or rel[i][j] > threshold)),
                key=lambda j, i=i: -strength[i][j],
            )
            for i in range(K)
        ]
        out.append((lists, strength, candidates))
    return env, out


@pytest.mark.parametrize("rings,max_neighbors", [(1, 6), (2, 6), (2, 2)])
def test_neighbors_symmetric_capped_sorted(rings, max_neighbors):
    env, episodes = neighbor_setup(rings, max_neighbors)
    E, K = len(episodes), env.num_agents
    index, mask = env.neighbor_index, env.neighbor_mask
    assert index.shape == (E, K, max_neighbors) and mask.shape == index.shape
    assert torch.equal(mask, index >= 0)
    total = 0
    for e, (lists, strength, candidates) in enumerate(episodes):
        for i in range(K):
            row = index[e, i].tolist()
            n = len(lists[i])
            assert row[:n] == lists[i] and all(j == -1 for j in row[n:])  # padding at the end
            assert len(lists[i]) <= max_neighbors
            assert i not in lists[i]
            assert len(set(lists[i])) == len(lists[i])
            values = [strength[i][j] for j in lists[i]]
            assert values == sorted(values, reverse=True)
            for j in lists[i]:
                assert i in lists[j]  # symmetric
            # only coupled links, and only among the strongest candidates
            assert set(lists[i]) <= set(candidates[i][:max_neighbors])
            total += len(lists[i])
    assert total > 0


@pytest.mark.parametrize(
    "rings,max_neighbors",
    [(1, 6), (2, 6), (2, 2)],
)
def test_neighbors_keep_every_mutually_strongest_pair(rings, max_neighbors):
    """j, i among each other's strongest max_neighbors candidates -> neighbors (with rings=1 and a
    cap of 6 the cap cannot bind, so the neighbors are exactly the coupled links)."""
    env, episodes = neighbor_setup(rings, max_neighbors)
    K = env.num_agents
    for lists, _, candidates in episodes:
        if K - 1 <= max_neighbors:
            assert lists == candidates
        for i in range(K):
            for j in candidates[i][:max_neighbors]:
                if i in candidates[j][:max_neighbors]:
                    assert j in lists[i], (i, j, lists)


def test_hex_centers_ring_counts():
    for rings in range(0, 5):
        centres = hex_centers(rings, 500.0)
        assert centres.shape == (1 + 3 * rings * (rings + 1), 2)
        assert torch.unique(centres.round(decimals=6), dim=0).shape[0] == centres.shape[0]


# --- seeding and batching -----------------------------------------------------------------------------


def trajectory(config, purpose, seed, episodes, actions):
    env = PowerEnv(config, purpose, seed, episodes)
    records = run_env(env, actions)
    gains = torch.stack([before["gain"] for before, _ in records])
    own = torch.stack([before["own"] for before, _ in records])
    rewards = torch.stack([step.reward for _, step in records])
    se = torch.stack([step.spectral_efficiency for _, step in records])
    return env, gains, own, rewards, se, env.delays()


def test_same_seed_same_trajectory_and_different_seeds_differ():
    config = tiny(**{"power.traffic.arrival_rate_pps": 50.0})
    actions = random_actions(config.traffic.slots, 2, config.num_links, config.power_levels)
    a = trajectory(config, "dataset", 4, [0, 1], actions)
    b = trajectory(config, "dataset", 4, [0, 1], actions)
    for x, y in zip(a[1:5], b[1:5], strict=True):
        assert torch.equal(x, y)
    assert torch.equal(a[0].user_xy, b[0].user_xy)
    assert torch.equal(a[5].delay_s, b[5].delay_s) and a[5].delay_s.numel() > 0
    for other in (
        trajectory(config, "dataset", 5, [0, 1], actions),  # another seed
        trajectory(config, "exploration", 4, [0, 1], actions),  # another purpose, same seed
        trajectory(config, "dataset", 4, [2, 3], actions),  # other episodes
    ):
        assert not torch.equal(a[0].user_xy, other[0].user_xy)
        assert not torch.allclose(a[1][0] / a[0].path_gain, other[1][0] / other[0].path_gain)
        assert not torch.equal(a[3], other[3])
    # episodes within one batch differ from each other
    assert not torch.equal(a[0].user_xy[0], a[0].user_xy[1])


def test_episode_identical_alone_or_in_batch():
    config = tiny(**{"power.traffic.arrival_rate_pps": 50.0, "power.traffic.slots": 120})
    K = config.num_links
    actions = random_actions(config.traffic.slots, 2, K, config.power_levels, seed=5)
    env_b, gains_b, own_b, rewards_b, se_b, delays_b = trajectory(config, "evaluation", 0, [0, 3], actions)
    env_a, gains_a, own_a, rewards_a, se_a, delays_a = trajectory(
        config, "evaluation", 0, [3], actions[:, 1:]
    )
    # the realization (layout, fading past one chunk, arrivals) is bit-identical
    assert torch.equal(env_a.user_xy[0], env_b.user_xy[1])
    assert torch.equal(env_a.neighbor_index[0], env_b.neighbor_index[1])
    assert torch.equal(gains_a[:, 0], gains_b[:, 1])
    close_own(own_a[:, 0], own_b[:, 1])
    close(rewards_a[:, 0], rewards_b[:, 1], rtol=1e-12)
    close(se_a[:, 0], se_b[:, 1], rtol=1e-12, atol=1e-15)
    alone = delays_by_link(delays_a, 1, K)[0]
    batched = delays_by_link(delays_b, 2, K)[1]
    for x, y in zip(alone, batched, strict=True):
        assert [a for a, _ in x] == [a for a, _ in y]
        close([d for _, d in x], [d for _, d in y], rtol=1e-12)
    assert delays_a.undelivered[0] == delays_b.undelivered[1]


# --- transmission rules -------------------------------------------------------------------------------


def test_empty_queue_transmits_nothing():
    config = tiny(**{"power.traffic.arrival_rate_pps": 0.0, "power.traffic.slots": 10})
    env = PowerEnv(config, "evaluation", 0, [0, 1])
    observation = env.reset()
    full = torch.full((2, config.num_links), config.power_levels - 1)
    noise = dbm_to_watt(config.noise_dbm)
    for _ in range(10):
        assert torch.all(observation.own[..., 1] == 0)  # previous power
        noise_only = torch.full((2, 7), noise, dtype=torch.float64)
        close(observation.own[..., 3], noise_only, rtol=1e-12)  # no interference
        step = env.step(full)
        assert torch.all(step.spectral_efficiency == 0) and torch.all(step.served_bits == 0)
        assert torch.all(step.reward == 0)
        observation = step.observation
    d = env.delays()
    assert d.delay_s.numel() == 0 and d.undelivered.tolist() == [0, 0]


def test_idle_links_are_silent_while_others_transmit():
    config = tiny(**{"power.traffic.arrival_rate_pps": 10.0})
    env = PowerEnv(config, "evaluation", 2, [0, 1])
    env.reset()
    full = torch.full((2, config.num_links), config.power_levels - 1)
    levels = power_levels(config)
    idle = busy = 0
    for _ in range(config.traffic.slots):
        active = env.backlog > 0
        step = env.step(full)
        assert torch.all(step.spectral_efficiency[~active] == 0)
        assert torch.all(step.spectral_efficiency[active] > 0)
        if step.observation is not None:
            previous = step.observation.own[..., 1]
            assert torch.all(previous[~active] == 0)
            close(previous[active], torch.full_like(previous[active], levels[-1]), rtol=1e-12)
        idle += int((~active).sum())
        busy += int(active.sum())
    assert idle > 0 and busy > 0


def test_step_after_the_end_raises():
    config = tiny(**{"power.traffic.slots": 2})
    env = PowerEnv(config)
    env.reset()
    zeros = torch.zeros(1, 7, dtype=torch.long)
    assert not env.step(zeros).done
    assert env.step(zeros).done
    with pytest.raises(RuntimeError):
        env.step(zeros)


def test_power_levels_match_the_paper():
    config = tiny()
    env = PowerEnv(config)
    expected = [0.0] + [dbm_to_watt(23.0 * i / 5) for i in range(6)]
    close(env.levels, expected, rtol=1e-12)
    assert env.num_actions == 7
    assert float(env.levels[-1]) == pytest.approx(0.19953, rel=1e-4)
