"""The five power-allocation baselines and the policy/rollout plumbing."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from hodt.baselines.policy import GlobalPolicy, LocalPolicy, UniformRandom, act
from hodt.baselines.power import (
    POWER_INFORMATION,
    POWER_METHODS,
    DelayedITLinQ,
    DelayedWMMSE,
    FullPower,
    IdealWMMSE,
    ITLinQ,
    ITLinQOwnSNR,
    make_power_policy,
)
from hodt.baselines.wmmse import quantize_power, wmmse
from hodt.config import key_dict, load
from hodt.envs.power import PowerEnv, PowerState
from hodt.evaluate.delays import delay_stats
from hodt.rollout import rollout
from hodt.scenarios import DT_INFORMATION, SCENARIOS
from reference_power import itlinq_reference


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


# --- ITLinQ's three forms against a per-link loop ------------------------------------------------------


def random_slots(seed: int, slots: int = 4, episodes: int = 3):
    """``slots`` consecutive global states of a 2-ring layout, with random backlogs (some empty)
    in place of the simulator's, and each slot's (gain, previous gain) as the simulator had them."""
    config = load(overrides={"power.rings": 2, "power.traffic.slots": slots + 1})
    env = PowerEnv(config.power, "evaluation", seed, range(episodes))
    env.reset()
    g = torch.Generator().manual_seed(seed)
    states = []
    for _ in range(slots):
        s = env.global_state()
        backlog = torch.randint(0, 5, s.backlog.shape, generator=g).double() * 5e5
        backlog += torch.rand(s.backlog.shape, generator=g, dtype=torch.float64)  # no ties
        backlog[backlog < 5e5] = 0.0
        states.append(replace(s, gain=s.gain.clone(), previous_gain=s.previous_gain.clone(), backlog=backlog))
        env.step(torch.randint(0, env.num_actions, s.backlog.shape, generator=g))
    return config, env, states


def reference_actions(gain, backlog, state, m_db, eta, own_snr, full):
    """(E, K) actions of the per-link reference on each episode's ``gain`` [e][j][k]."""
    p, noise = float(state.power_levels_w[-1]), state.noise_w
    rows = [itlinq_reference(gain[e].tolist(), backlog[e].tolist(), p, noise, m_db, eta, own_snr)
            for e in range(len(backlog))]
    return torch.tensor([[full if on else 0 for on in row] for row in rows])


@pytest.mark.parametrize("seed,m_db,eta", [(0, 7.5, 0.5), (1, 0.0, 0.75), (2, 5.0, 0.5), (3, 10.0, 0.25)])
def test_itlinq_forms_equal_the_per_link_reference(seed, m_db, eta):
    overrides = {"power.rings": 2, "baselines.itlinq_m_db": m_db, "baselines.itlinq_eta": eta,
                 "baselines.itlinq_own_snr_m_db": m_db, "baselines.itlinq_own_snr_eta": eta}
    config = load(overrides=overrides)
    _, env, states = random_slots(seed)
    own, victim = ITLinQOwnSNR(env, config.baselines), ITLinQ(env, config.baselines)
    full = config.power.power_levels - 1
    forms_differ = clashes = 0
    for s in states:
        expected_own = reference_actions(s.gain, s.backlog, s, m_db, eta, True, full)
        expected_victim = reference_actions(s.gain, s.backlog, s, m_db, eta, False, full)
        assert torch.equal(own.act(s), expected_own)
        assert torch.equal(victim.act(s), expected_victim)
        forms_differ += int((expected_own != expected_victim).sum())
        clashes += int(((s.backlog > 0) & (expected_own == 0)).sum())
    assert clashes > 0  # the test exercises silencing, not only "everyone on"
    if seed in (0, 1):  # and, on these, slots where the two tests decide differently
        assert forms_differ > 0


def test_itlinq_own_snr_by_hand():
    # noise 1, full power 1, M = 1 (0 dB), eta = 1/2: limit_i = sqrt(SNR_i)
    config = tiny(**{"baselines.itlinq_own_snr_m_db": 0.0, "baselines.itlinq_own_snr_eta": 0.5,
                     "baselines.itlinq_m_db": 0.0, "baselines.itlinq_eta": 0.5})
    own, victim = ITLinQOwnSNR(make_env(config), config.baselines), ITLinQ(make_env(config), config.baselines)
    own.full = victim.full = 3
    # link 0 first (SNR 1e4, limit 100); candidate link 1 has SNR 1e2 (limit 10); INR_{1->0} = 50:
    # the victim's test passes (50 <= 100), the candidate's own fails (50 > 10)
    g = [[1e4, 1.0], [50.0, 1e2]]
    assert victim.act(state([g], [[10.0, 5.0]])).tolist() == [[3, 3]]
    assert own.act(state([g], [[10.0, 5.0]])).tolist() == [[3, 0]]
    # with the order reversed the candidate is link 0 (limit 100): INR_{1->0} = 50 and INR_{0->1} = 1
    # pass its own tests
    assert own.act(state([g], [[5.0, 10.0]])).tolist() == [[3, 3]]


def test_delayed_itlinq_decides_on_the_previous_slots_gains():
    """At slot t: the ITLinQ rule on slot t-1's gains (slot 0: the channel of slot -1, as delayed
    WMMSE) with slot t's backlogs, along the simulator's own play."""
    m_db, eta = 2.5, 0.75
    config = load(overrides={"power.rings": 2, "power.traffic.slots": 12,
                             "power.traffic.arrival_rate_pps": 40.0,
                             "baselines.delayed_itlinq_m_db": m_db, "baselines.delayed_itlinq_eta": eta})
    env = PowerEnv(config.power, "evaluation", 5, range(3))
    policy = make_power_policy("delayed_itlinq", env, config.baselines)
    assert isinstance(policy, DelayedITLinQ) and isinstance(policy, GlobalPolicy)
    full = config.power.power_levels - 1
    observation = env.reset()
    previous = env.previous_gain.clone()  # slot -1's channel
    done, changed, silenced = False, 0, 0
    while not done:
        s = env.global_state()
        assert torch.equal(s.previous_gain, previous) and not torch.equal(s.gain, previous)
        actions = act(policy, env, observation)
        expected = reference_actions(previous, s.backlog, s, m_db, eta, False, full)
        assert torch.equal(actions, expected)
        # what the rule would decide on the current gains differs on some slots
        changed += int((reference_actions(s.gain, s.backlog, s, m_db, eta, False, full) != expected).sum())
        silenced += int(((s.backlog > 0) & (actions == 0)).sum())
        previous = s.gain.clone()
        step = env.step(actions)
        observation, done = step.observation, step.done
    assert changed > 0 and silenced > 0


def test_itlinq_forms_read_their_own_constants():
    base = tiny()
    moved = tiny(**{"baselines.itlinq_own_snr_m_db": -3.0, "baselines.itlinq_own_snr_eta": 0.25,
                    "baselines.delayed_itlinq_m_db": 12.0, "baselines.delayed_itlinq_eta": 0.9})
    env = make_env(base)
    for cls in (ITLinQ, ITLinQOwnSNR, DelayedITLinQ):
        a, b = cls(env, base.baselines), cls(env, moved.baselines)
        m_db, eta = getattr(base.baselines, cls.m_field), getattr(base.baselines, cls.eta_field)
        assert (a.m, a.eta) == (10 ** (m_db / 10), eta)
        if cls is ITLinQ:
            assert (a.m, a.eta) == (b.m, b.eta)
        else:
            assert (a.m, a.eta) != (b.m, b.eta)


def test_new_itlinq_constants_leave_stage_keys_unchanged_at_their_defaults():
    baselines = tiny().baselines
    new = ("itlinq_own_snr_m_db", "itlinq_own_snr_eta", "delayed_itlinq_m_db", "delayed_itlinq_eta")
    assert not set(new) & set(key_dict(baselines))
    assert set(key_dict(baselines)) >= {"itlinq_m_db", "itlinq_eta", "wmmse_max_iters"}
    for name in new:
        moved = tiny(**{f"baselines.{name}": getattr(baselines, name) / 2}).baselines
        assert set(key_dict(moved)) - set(key_dict(baselines)) == {name}


# --- information labels -------------------------------------------------------------------------------


def test_power_information_labels_every_method_truthfully():
    assert POWER_METHODS == ("full_power", "random_power", "itlinq", "itlinq_own_snr", "delayed_itlinq",
                             "wmmse", "delayed_wmmse")
    assert POWER_INFORMATION == {"full_power": "local", "random_power": "local", "itlinq": "genie",
                                 "itlinq_own_snr": "genie", "delayed_itlinq": "delayed", "wmmse": "genie",
                                 "delayed_wmmse": "delayed"}
    scenario = SCENARIOS["power"]
    assert tuple(scenario.information) == scenario.methods == POWER_METHODS
    assert scenario.information == POWER_INFORMATION and DT_INFORMATION == "local"
    config = tiny(**{"baselines.itlinq_m_db": 0.0})
    env = make_env(config)
    env.reset()
    for _ in range(2):
        env.step(torch.zeros(2, 7, dtype=torch.long))
    s = env.global_state()
    noise = replace(s, gain=s.gain.flip(0), previous_gain=s.previous_gain.flip(0))  # the episodes' swapped
    for name in POWER_METHODS:
        policy = make_power_policy(name, env, config.baselines)
        label = POWER_INFORMATION[name]
        assert type(policy).information == label, name
        assert isinstance(policy, LocalPolicy) == (label == "local"), name
        if label == "genie":  # blind to the previous slot's channel
            assert torch.equal(policy.act(s), policy.act(replace(s, previous_gain=noise.previous_gain)))
        if label == "delayed":  # blind to the current slot's channel
            assert torch.equal(policy.act(s), policy.act(replace(s, gain=noise.gain)))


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
    empty = torch.zeros(0, dtype=torch.float64)
    stats = delay_stats(PacketDelays(delays, zeros, zeros, zeros, torch.tensor([0.0]), empty, empty.long()))
    assert stats["mean_ms"] == pytest.approx(50.5) and stats["delivered_mean_ms"] == pytest.approx(50.5)
    assert stats["p90_ms"] == pytest.approx(90.1)  # linear interpolation, as torch.quantile
    assert stats["p99_ms"] == pytest.approx(99.01)
    assert stats["delivered"] == 100 and stats["undelivered"] == 0
    # three packets left queued, 1 s old at the end: they count, at their age, in all but the
    # paper's delivered-only mean
    ages = torch.ones(3, dtype=torch.float64)
    stats = delay_stats(PacketDelays(delays, zeros, zeros, zeros, torch.tensor([3.0]), ages,
                                     torch.zeros(3, dtype=torch.long)))
    assert stats["mean_ms"] == pytest.approx((5050 + 3000) / 103)
    assert stats["delivered_mean_ms"] == pytest.approx(50.5)
    assert stats["p99_ms"] == pytest.approx(1000.0)
    assert stats["delivered"] == 100 and stats["undelivered"] == 3
    # nothing delivered: the episode still has a delay, its packets' ages
    ages = torch.tensor([0.5, 0.25], dtype=torch.float64)
    stats = delay_stats(PacketDelays(empty, empty.long(), empty.long(), empty.long(), torch.tensor([2.0]),
                                     ages, torch.zeros(2, dtype=torch.long)))
    assert stats["mean_ms"] == pytest.approx(375.0) and stats["delivered_mean_ms"] is None
    assert stats["delivered"] == 0 and stats["undelivered"] == 2
    nothing = PacketDelays(empty, empty.long(), empty.long(), empty.long(), torch.tensor([0.0]), empty,
                           empty.long())
    stats = delay_stats(nothing)
    assert stats["mean_ms"] is None and stats["p99_ms"] is None  # no packet arrived at all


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
