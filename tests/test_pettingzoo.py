"""The PettingZoo adapter passes the library's own API test and mirrors the batched simulator."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test

from hodt.adapters.pettingzoo import parallel_env
from hodt.errors import UserError
from hodt.scenarios import SCENARIOS

SLOTS = {"power.traffic.slots": 30, "beam.traffic.slots": 30}  # past the 24 slots of the tiny config


@pytest.fixture(scope="module")
def config(tiny_config):
    return tiny_config(**SLOTS)


@pytest.mark.parametrize("scenario", ["power", "beam"])
def test_parallel_api_test(scenario, config):
    parallel_api_test(parallel_env(scenario, config, seed=1), num_cycles=40)


def test_rewards_and_observations_equal_the_batched_simulator(config):
    adapter = parallel_env("power", config, seed=2)
    observations, _ = adapter.reset(seed=2)
    env = SCENARIOS["power"].make_env(config, "exploration", 2, [0], "cpu")
    observation = env.reset()
    rng = np.random.default_rng(0)
    for _ in range(config.power.traffic.slots - 1):
        own = torch.stack(
            [torch.from_numpy(observations[a][: observation.own.shape[-1]]) for a in adapter.agents]
        )
        assert torch.allclose(own.double(), observation.own[0].double().float().double(), rtol=1e-6)
        actions = rng.integers(env.num_actions, size=env.num_agents)
        chosen = dict(zip(adapter.agents, actions.tolist(), strict=True))
        observations, rewards, _, truncations, _ = adapter.step(chosen)
        step = env.step(torch.tensor(actions)[None])
        assert [rewards[a] for a in adapter.possible_agents] == step.reward[0].tolist()
        assert not any(truncations.values())
        observation = step.observation
    *_, truncations, _ = adapter.step({a: 0 for a in adapter.agents})
    assert all(truncations.values()) and adapter.agents == []


def test_bad_actions_are_refused(config):
    adapter = parallel_env("beam", config)
    adapter.reset(seed=0)
    with pytest.raises(UserError, match="missing"):
        adapter.step({})
    with pytest.raises(UserError, match="integers in"):
        adapter.step({a: 99 for a in adapter.agents})
