"""The five power-allocation baselines and the policy/rollout plumbing."""

from __future__ import annotations

import pytest
import torch

from hodt.baselines.policy import GlobalPolicy, LocalPolicy, UniformRandom, act
from hodt.baselines.power import (
    POWER_METHODS,
    DelayedWMMSE,
    FullPower,
    IdealWMMSE,
    ITLinQ,
    make_power_policy,
)
from hodt.baselines.wmmse import quantize_power, wmmse
from hodt.config import load
from hodt.envs.power import PowerEnv, PowerState
from hodt.evaluate.delays import delay_stats
from hodt.rollout import rollout


def tiny(**overrides):
    values = {"power.rings": 1, "power.traffic.slots": 30}
    values.update(overrides)
    return load(overrides=values)


def make_env(config, seed=0, episodes=(0, 1)):
    return PowerEnv(config.power, "evaluation", seed, list(episodes))


def state(gain, backlog, previous_gain=None, noise=1.0, levels=(0.0, 0.25, 0.5, 1.0)):
    gain = torch.as_tensor(gain, dtype=torch.float64)
    return PowerState(
        gain=gain,
        previous_gain=gain if previous_gain is None else torch.as_tensor(previous_gain, dtype=torch.float64),
        backlog=torch.as_tensor(backlog, dtype=torch.float64),
        noise_w=noise,
        power_levels_w=torch.tensor(levels, dtype=torch.float64),
    )


# --- full and random power ----------------------------------------------------------------------------


def test_full_power_always_max_level():
    config = tiny(**{"power.traffic.arrival_rate_pps": 40.0})
    env = make_env(config)
    policy = FullPower(env)
    assert isinstance(policy, LocalPolicy)
    result = rollout(env, policy)
    assert result.actions.shape == (30, 2, 7)
    assert torch.all(result.actions == config.power.power_levels - 1)
    # and the simulator applied the largest power wherever the queue was non-empty
    env2 = make_env(config)
    observation = env2.reset()
    top = float(env2.levels[-1])
    for _ in range(29):
        active = env2.backlog > 0
        observation = env2.step(policy.act(observation)).observation
        assert torch.all(observation.own[..., 1][active] == top)
        assert torch.all(observation.own[..., 1][~active] == 0)


def test_random_power_is_uniform():
    config = tiny(**{"power.traffic.slots": 400})
    env = make_env(config, episodes=range(3))
    observation = env.reset()
    policy = UniformRandom(env, seed=0)
    draws = torch.stack([policy.act(observation) for _ in range(400)])  # (T, E, K)
    A = config.power.power_levels
    assert draws.dtype == torch.long and draws.min() >= 0 and draws.max() < A
    counts = torch.bincount(draws.reshape(-1), minlength=A).double()
    expected = draws.numel() / A
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 27.9  # chi-square, 6 degrees of freedom, p = 1e-4
    # consecutive draws are not correlated: pairs (a_t, a_{t+1}) are uniform over A^2 too
    pairs = (draws[:-1] * A + draws[1:]).reshape(-1)
    pair_counts = torch.bincount(pairs, minlength=A * A).double()
    pair_expected = pairs.numel() / (A * A)
    assert float(((pair_counts - pair_expected) ** 2 / pair_expected).sum()) < 95.0  # 48 dof, p ~ 5e-5


def test_random_power_is_seeded_per_episode():
    config = tiny()
    env = make_env(config, episodes=(0, 3))

    def draws(policy, slots=150):  # crosses a chunk boundary (100)
        return torch.stack([policy.act(None) for _ in range(slots)])

    a = draws(UniformRandom(env, seed=1))
    assert torch.equal(a, draws(UniformRandom(env, seed=1)))
    assert not torch.equal(a, draws(UniformRandom(env, seed=2)))
    alone = draws(UniformRandom(make_env(config, episodes=(3,)), seed=1))
    assert torch.equal(alone[:, 0], a[:, 1])
    assert not torch.equal(a[:, 0], a[:, 1])
    # the actions do not depend on the channel realization
    other_channel = draws(UniformRandom(make_env(config, seed=9, episodes=(0, 3)), seed=1))
    assert torch.equal(other_channel, a)


# --- ITLinQ -------------------------------------------------------------------------------------------


def itlinq(config=None):
    config = config or tiny()
    return ITLinQ(make_env(config), config.baselines)


def test_itlinq_by_hand():
    # noise 1, full power 1: SNR_k = g_kk, M = 10^2.5, eta = 1/2 -> limit_k = 316.2 sqrt(g_kk)
    policy = itlinq(tiny(**{"baselines.itlinq_m_db": 25.0}))
    full = 3  # the last of the 4 levels given in `state`
    policy.full = full
    g = [[1e4, 1e5, 1.0], [1.0, 1e4, 1.0], [1.0, 1.0, 1e4]]  # tx0 -> rx1 is 1e5 > 31623
    assert policy.act(state([g], [[5.0, 10.0, 1.0]])).tolist() == [[0, full, full]]
    assert policy.act(state([g], [[10.0, 5.0, 1.0]])).tolist() == [[full, 0, full]]
    assert policy.act(state([g], [[5.0, 0.0, 1.0]])).tolist() == [[full, 0, full]]
    # the same clash from the other direction (tx1 -> rx0)
    gt = [[1e4, 1.0, 1.0], [1e5, 1e4, 1.0], [1.0, 1.0, 1e4]]
    assert policy.act(state([gt], [[5.0, 10.0, 1.0]])).tolist() == [[0, full, full]]
    # each receiver uses its own SNR: rx0 has SNR 1 (limit 316), rx1 SNR 1e4 (limit 31623)
    weak = [[1.0, 1e3, 1.0], [1.0, 1e4, 1.0], [1.0, 1.0, 1e4]]  # INR 1e3 at rx1: fine
    assert policy.act(state([weak], [[5.0, 10.0, 1.0]])).tolist() == [[full, full, full]]
    weak_rx0 = [[1.0, 1.0, 1.0], [1e3, 1e4, 1.0], [1.0, 1.0, 1e4]]  # INR 1e3 at rx0 > 316
    assert policy.act(state([weak_rx0], [[5.0, 10.0, 1.0]])).tolist() == [[0, full, full]]


def test_itlinq_schedules_nothing_with_empty_queues():
    config = tiny(**{"power.traffic.arrival_rate_pps": 0.0})
    env = make_env(config)
    env.reset()
    policy = ITLinQ(env, config.baselines)
    assert isinstance(policy, GlobalPolicy)
    assert torch.all(policy.act(env.global_state()) == 0)
    # a lone non-empty link is scheduled, the empty ones stay silent
    s = env.global_state()
    backlog = torch.zeros_like(s.backlog)
    backlog[:, 4] = 1.0
    s = PowerState(s.gain, s.previous_gain, backlog, s.noise_w, s.power_levels_w)
    actions = policy.act(s)
    assert actions[:, 4].tolist() == [6, 6]
    assert torch.all(actions[:, [0, 1, 2, 3, 5, 6]] == 0)


@pytest.mark.parametrize("seed,m_db", [(0, 25.0), (1, 25.0), (0, 5.0), (1, 5.0), (2, 0.0)])
def test_itlinq_condition_pairwise_and_greedy(seed, m_db):
    """Scheduled links satisfy INR_{j->i} <= M SNR_i^eta both ways; every skipped non-empty link
    clashes with a scheduled link of higher priority (larger backlog)."""
    config = load(overrides={"power.rings": 2, "power.traffic.slots": 2, "baselines.itlinq_m_db": m_db})
    env = PowerEnv(config.power, "evaluation", seed, range(4))
    env.reset()
    s = env.global_state()
    g = torch.Generator().manual_seed(seed)
    backlog = torch.randint(0, 4, s.backlog.shape, generator=g).double() * 5e5
    backlog += torch.rand(s.backlog.shape, generator=g, dtype=torch.float64)  # no ties
    backlog[backlog < 5e5] = 0.0
    s = PowerState(s.gain, s.previous_gain, backlog, s.noise_w, s.power_levels_w)
    policy = ITLinQ(env, config.baselines)
    actions = policy.act(s)
    full = config.power.power_levels - 1
    m = 10 ** (config.baselines.itlinq_m_db / 10)
    eta = config.baselines.itlinq_eta
    assert m == pytest.approx(10 ** (m_db / 10)) and eta == 0.5
    p, noise = float(s.power_levels_w[-1]), s.noise_w
    skipped_total = scheduled_total = 0
    for e in range(4):
        gain = s.gain[e].tolist()
        K = len(gain)
        snr = [gain[k][k] * p / noise for k in range(K)]

        def ok(i, j, gain=gain, snr=snr):
            inr_ji, inr_ij = gain[j][i] * p / noise, gain[i][j] * p / noise
            return inr_ji <= m * snr[i] ** eta and inr_ij <= m * snr[j] ** eta

        on = [k for k in range(K) if actions[e, k] == full]
        assert all(int(a) in (0, full) for a in actions[e])
        for i in on:
            assert backlog[e, i] > 0
            assert all(ok(i, j) for j in on if j != i)
        for i in range(K):
            if i in on or backlog[e, i] == 0:
                continue
            assert any(not ok(i, j) and backlog[e, j] > backlog[e, i] for j in on)
            skipped_total += 1
        # the longest queue is always served
        assert int(torch.argmax(backlog[e])) in on
        scheduled_total += len(on)
    assert scheduled_total > 0
    if m_db < 10:  # with the default M = 25 dB few links ever clash on this layout
        assert skipped_total > 0


# --- WMMSE, ideal and delayed -------------------------------------------------------------------------


def two_channels():
    """Two 2-link channels in which opposite links should be switched off."""
    first = [[[1e3, 50.0], [50.0, 1.0]]]  # link 0 strong, link 1 weak and badly interfered
    second = [[[1.0, 50.0], [50.0, 1e3]]]  # the reverse
    return first, second


def test_ideal_wmmse_uses_current_gain_and_delayed_the_previous():
    config = tiny()
    env = make_env(config)
    current, previous = two_channels()
    levels = (0.0, 0.1, 0.3, 1.0)
    s = state(current, [[2.0, 1.0]], previous_gain=previous, levels=levels)
    ideal = IdealWMMSE(env, config.baselines).act(s)
    delayed = DelayedWMMSE(env, config.baselines).act(s)
    b = config.baselines
    weights = torch.tensor([[1.0, 0.5]], dtype=torch.float64)

    def expected(gain):
        power = wmmse(
            torch.tensor(gain, dtype=torch.float64), weights, 1.0, 1.0, b.wmmse_max_iters, b.wmmse_tol
        )
        return quantize_power(power, torch.tensor(levels, dtype=torch.float64))

    assert torch.equal(ideal, expected(current))
    assert torch.equal(delayed, expected(previous))
    assert ideal.tolist() == [[3, 0]] and delayed.tolist() == [[0, 3]]
    # with both channels equal, ideal and delayed agree
    same = state(current, [[2.0, 1.0]], previous_gain=current, levels=levels)
    assert torch.equal(DelayedWMMSE(env, b).act(same), ideal)


def test_wmmse_weights_are_backlogs():
    config = tiny()
    env = make_env(config)
    g = [[[1e3, 10.0], [10.0, 1e3]]]
    policy = IdealWMMSE(env, config.baselines)
    assert policy.act(state(g, [[0.0, 0.0]])).tolist() == [[0, 0]]  # nothing queued: silent
    assert policy.act(state(g, [[0.0, 3e5]])).tolist()[0][0] == 0  # zero weight -> zero power
    # scaling every backlog does not change the decision
    a = policy.act(state(g, [[1e5, 3e5]]))
    assert torch.equal(a, policy.act(state(g, [[1e6, 3e6]])))


def test_env_global_state_carries_previous_gain():
    config = tiny()
    env = make_env(config)
    env.reset()
    previous = env.global_state().gain.clone()
    for _ in range(3):
        env.step(torch.zeros(2, 7, dtype=torch.long))
        s = env.global_state()
        assert torch.equal(s.previous_gain, previous)
        assert torch.equal(s.gain, env.gain) and torch.equal(s.backlog, env.backlog)
        assert not torch.equal(s.gain, s.previous_gain)
        previous = s.gain.clone()


# --- the policy plumbing ------------------------------------------------------------------------------


def test_act_hands_each_policy_its_information():
    config = tiny()
    env = make_env(config)
    observation = env.reset()
    seen = {}

    class Local(LocalPolicy):
        def act(self, x):
            seen["local"] = x
            return torch.zeros(2, 7, dtype=torch.long)

    class Global(GlobalPolicy):
        def act(self, x):
            seen["global"] = x
            return torch.zeros(2, 7, dtype=torch.long)

    act(Local(), env, observation)
    act(Global(), env, observation)
    assert seen["local"] is observation
    assert isinstance(seen["global"], PowerState)
    with pytest.raises(TypeError):
        act(object(), env, observation)


def test_every_method_runs_and_scores_on_common_traffic():
    config = tiny(**{"power.traffic.arrival_rate_pps": 40.0})
    totals = set()
    for name in POWER_METHODS:
        env = make_env(config, seed=4)
        policy = make_power_policy(name, env, config.baselines, seed=4)
        result = rollout(env, policy)
        stats = delay_stats(result.delays)
        assert stats["delivered"] > 0 and stats["mean_ms"] > 0
        assert stats["mean_ms"] <= stats["p99_ms"] + 1e-9 and stats["p90_ms"] <= stats["p99_ms"]
        assert torch.all(result.returns <= 0)
        totals.add(stats["delivered"] + stats["undelivered"])  # same arrivals for every method
    assert len(totals) == 1
    with pytest.raises(KeyError):
        make_power_policy("nope", make_env(config), config.baselines)


def test_rollout_returns_sum_rewards():
    config = tiny()
    env = make_env(config)
    result = rollout(env, FullPower(env))
    env2 = make_env(config)
    observation = env2.reset()
    total = torch.zeros(2, 7, dtype=torch.float64)
    done = False
    while not done:
        step = env2.step(FullPower(env2).act(observation))
        total += step.reward
        observation, done = step.observation, step.done
    torch.testing.assert_close(result.returns, total, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(result.delays.delay_s, env2.delays().delay_s, rtol=1e-12, atol=0.0)


def test_delay_stats_by_hand():
    from hodt.envs.traffic import PacketDelays

    delays = torch.arange(1, 101, dtype=torch.float64) / 1e3  # 1..100 ms
    zeros = torch.zeros(100, dtype=torch.long)
    stats = delay_stats(PacketDelays(delays, zeros, zeros, zeros, torch.tensor([3.0])))
    assert stats["mean_ms"] == pytest.approx(50.5)
    assert stats["p90_ms"] == pytest.approx(90.1)  # linear interpolation, as torch.quantile
    assert stats["p99_ms"] == pytest.approx(99.01)
    assert stats["delivered"] == 100 and stats["undelivered"] == 3
    empty = torch.zeros(0, dtype=torch.float64)
    stats = delay_stats(PacketDelays(empty, empty.long(), empty.long(), empty.long(), torch.tensor([2.0])))
    assert stats["mean_ms"] is None and stats["p99_ms"] is None
    assert stats["delivered"] == 0 and stats["undelivered"] == 2


def test_transmit_fraction_counts_queued_slots_by_hand():
    config = tiny(**{"power.traffic.arrival_rate_pps": 10.0})
    env = make_env(config, seed=3)
    observation, queued, sent, done = env.reset(), 0, 0, False
    policy = make_power_policy("random_power", env, config.baselines, seed=3)
    actions = []
    while not done:
        action = act(policy, env, observation)
        actions.append(action)
        has_packets = env.backlog > 0
        queued += int(has_packets.sum())
        sent += int((has_packets & (action > 0)).sum())
        step = env.step(action)
        observation, done = step.observation, step.done
    again = make_env(config, seed=3)
    result = rollout(again, make_power_policy("random_power", again, config.baselines, seed=3))
    assert torch.equal(result.actions, torch.stack(actions))
    assert 0 < queued < 2 * 7 * 30  # some slots have empty queues at this load
    assert result.transmit_fraction == pytest.approx(sent / queued, rel=1e-12)
    assert rollout(make_env(config, seed=3), FullPower(env)).transmit_fraction == 1.0


def test_itlinq_at_its_default_constants_silences_links():
    config = load("paper", {"power.traffic.slots": 100})
    env = make_env(config, seed=100)
    fraction = rollout(env, make_power_policy("itlinq", env, config.baselines)).transmit_fraction
    assert 0.5 < fraction < 0.9  # it schedules: a sizeable share of queued links stays silent
