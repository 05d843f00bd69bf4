"""PettingZoo ``ParallelEnv`` view of one episode of either simulator, for other MARL libraries.

Agents are ``agent_0 .. agent_{K-1}``. Agent k observes its aggregate information X_k flattened:
O_k, then what each of its neighbor slots shares (zero where padded), then the neighbor mask;
its action is the scenario's discrete action index; its reward is r_k. Every episode runs the
configured number of slots and then truncates all agents together (the horizon is a time limit,
not a terminal state).

``reset(seed=s)`` selects episode 0 of seed ``s`` under the exploration purpose (never the
evaluation episode); each later ``reset()`` moves to the next episode of that seed.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from hodt import config as configuration
from hodt.config import Config
from hodt.errors import UserError
from hodt.scenarios import get as get_scenario


class HodtParallelEnv(ParallelEnv):
    metadata = {"name": "hodt_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self, scenario: str = "power", config: Config | None = None, seed: int = 0, device: str = "cpu"
    ):
        self.scenario = get_scenario(scenario)
        self.config = config or configuration.load("paper")
        self.device = device
        self.render_mode = None
        self._seed = seed
        self._episode = -1
        self._env = self._make(0)
        observation = self._env.reset()
        self._num_actions = self._env.num_actions
        K = self._env.num_agents
        self.possible_agents = [f"agent_{k}" for k in range(K)]
        self.agents: list[str] = []
        width = self._flatten(observation).shape[-1]
        self._observation_space = spaces.Box(-np.inf, np.inf, shape=(width,), dtype=np.float32)
        self._action_space = spaces.Discrete(self._num_actions)
        self.metadata = {**self.metadata, "name": f"hodt_{scenario}_v0"}

    def _make(self, episode: int):
        return self.scenario.make_env(self.config, "exploration", self._seed, [episode], self.device)

    @staticmethod
    def _flatten(observation) -> np.ndarray:
        own = observation.own[0].double()
        shared = (observation.neighbors[0].double() * observation.neighbor_mask[0, ..., None]).flatten(1)
        flat = torch.cat([own, shared, observation.neighbor_mask[0].double()], dim=-1)
        return flat.float().cpu().numpy()

    def observation_space(self, agent):
        return self._observation_space

    def action_space(self, agent):
        return self._action_space

    def _observations(self, observation) -> dict:
        flat = self._flatten(observation)
        return {agent: flat[k] for k, agent in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed, self._episode = int(seed), -1
        self._episode += 1
        self._env = self._make(self._episode)
        self._observation = self._env.reset()
        self.agents = list(self.possible_agents)
        return self._observations(self._observation), {agent: {} for agent in self.agents}

    def step(self, actions: dict):
        if not self.agents:
            raise UserError("step() after the episode ended; call reset()")
        missing = [agent for agent in self.agents if agent not in actions]
        if missing:
            raise UserError(f"step() needs an action for every live agent; missing {', '.join(missing)}")
        chosen = [int(actions[agent]) for agent in self.possible_agents]
        if any(not 0 <= a < self._num_actions for a in chosen):
            raise UserError(f"actions must be integers in [0, {self._num_actions - 1}], got {chosen}")
        result = self._env.step(torch.tensor([chosen], device=self._env.device))
        rewards = {agent: float(result.reward[0, k]) for k, agent in enumerate(self.possible_agents)}
        done = result.done
        if done:  # the last slot: keep the final observation shape, then every agent leaves
            observations = {
                agent: np.zeros(self._observation_space.shape, np.float32) for agent in self.agents
            }
        else:
            self._observation = result.observation
            observations = self._observations(self._observation)
        terminations = {agent: False for agent in self.agents}
        truncations = {agent: done for agent in self.agents}
        infos = {agent: {} for agent in self.agents}
        if done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def render(self):
        return None

    def close(self):
        pass


def parallel_env(
    scenario: str = "power", config: Config | None = None, seed: int = 0, device: str = "cpu"
) -> HodtParallelEnv:
    """The PettingZoo entry point, e.g. ``parallel_env("beam", seed=3)``."""
    return HodtParallelEnv(scenario, config, seed, device)
