"""The exploration process of Sec. II-D, counted over long runs."""

from __future__ import annotations

import torch

from hodt.train.exploration import NeighborhoodExploration

K, ACTIONS = 6, 9
RING = torch.stack([(torch.arange(K) - 1) % K, (torch.arange(K) + 1) % K], dim=-1)  # two neighbors


def process(epsilon, hold, correlated=True, episodes=2, seed=0):
    index = RING.expand(episodes, K, 2).clone()
    mask = torch.ones(episodes, K, 2, dtype=torch.bool)
    generator = torch.Generator().manual_seed(seed)
    return NeighborhoodExploration(index, mask, ACTIONS, epsilon, hold, correlated, generator)


def run(explorer, slots, episodes=2):
    policy = torch.zeros(episodes, K, dtype=torch.long)  # the policy always plays action 0
    actions, exploring = zip(*(explorer(policy) for _ in range(slots)), strict=True)
    return torch.stack(actions), torch.stack(exploring)  # (T, E, K)


def test_exploring_share_matches_the_renewal_formula():
    epsilon, hold, slots = 0.05, 4, 20000
    _, exploring = run(process(epsilon, hold, correlated=False), slots)
    share = exploring.float().mean().item()
    expected = epsilon * hold / (1 - epsilon + epsilon * hold)  # H slots per cycle of 1/eps - 1 + H
    assert abs(share - expected) < 0.01, (share, expected)


def test_triggers_reach_exactly_the_neighborhood_and_the_rest_follow_the_policy():
    epsilon, slots = 0.1, 3000
    actions, exploring = run(process(epsilon, hold=1), slots)
    replay = torch.Generator().manual_seed(0)  # the same draws, in the same order
    reach = torch.eye(K, dtype=torch.bool)
    reach[torch.arange(K)[:, None], RING] = True
    for t in range(slots):
        centres = torch.rand(2, K, generator=replay) < epsilon
        draws = torch.randint(ACTIONS, (2, K), generator=replay)
        expected = (centres[:, :, None] & reach[None]).any(dim=1)  # union of D(c) over centres c
        assert torch.equal(exploring[t], expected)
        assert torch.equal(actions[t], torch.where(expected, draws, 0))


def test_commitments_last_hold_slots_with_one_action_and_ignore_new_triggers():
    hold = 5
    actions, exploring = run(process(0.2, hold), 4000)
    for e in range(2):
        for k in range(K):
            flags, played = exploring[:, e, k].tolist(), actions[:, e, k].tolist()
            t = 0
            while t < len(flags):
                if not flags[t]:
                    t += 1
                    continue
                block = range(t, min(t + hold, len(flags)))
                assert all(flags[s] for s in block), "a commitment ended early"
                assert len({played[s] for s in block}) == 1, "a committed agent changed its action"
                t += hold


def test_no_exploration_at_zero_epsilon():
    actions, exploring = run(process(0.0, 3), 500)
    assert not exploring.any() and not actions.any()


def test_without_correlation_exactly_the_centres_explore():
    epsilon, slots = 0.1, 2000
    actions, exploring = run(process(epsilon, hold=1, correlated=False), slots)
    replay = torch.Generator().manual_seed(0)  # the same draws, in the same order
    for t in range(slots):
        centres = torch.rand(2, K, generator=replay) < epsilon
        draws = torch.randint(ACTIONS, (2, K), generator=replay)
        assert torch.equal(exploring[t], centres)  # no neighbor is triggered
        assert torch.equal(actions[t], torch.where(centres, draws, 0))
