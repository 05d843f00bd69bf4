"""The registry of scenarios: how to build each simulator and its baselines by name."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from hodt.baselines.beam import BEAM_METHODS, make_beam_policy
from hodt.baselines.power import POWER_METHODS, make_power_policy
from hodt.config import Config
from hodt.envs.beam import SHARED_FEATURES, BeamEnv, own_feature_names
from hodt.envs.power import OWN_FEATURES, PowerEnv


@dataclass(frozen=True)
class Scenario:
    name: str
    make_env: Callable  # (config, purpose, seed, episodes, device) -> BatchedEnv
    methods: tuple[str, ...]
    make_policy: Callable  # (name, env, config, seed) -> policy
    complementary_delay_plot: bool  # CCDF on log axes (power) or CDF (beam), as in the paper
    section: str  # the config section of the scenario
    own_features: Callable  # (section config) -> names of O_k's entries
    shared_features: Callable  # (section config) -> names of what a neighbor shares

    @property
    def slots_field(self) -> str:
        """Dotted config path of the episode length."""
        return f"{self.section}.traffic.slots"


def _power_env(config: Config, purpose: str, seed: int, episodes, device):
    return PowerEnv(config.power, purpose, seed, episodes, device)


def _beam_env(config: Config, purpose: str, seed: int, episodes, device):
    return BeamEnv(config.beam, purpose, seed, episodes, device)


SCENARIOS = {
    "power": Scenario(
        name="power",
        make_env=_power_env,
        methods=POWER_METHODS,
        make_policy=lambda name, env, config, seed: make_power_policy(name, env, config.baselines, seed),
        complementary_delay_plot=True,
        section="power",
        own_features=lambda section: OWN_FEATURES,
        shared_features=lambda section: OWN_FEATURES,
    ),
    "beam": Scenario(
        name="beam",
        make_env=_beam_env,
        methods=BEAM_METHODS,
        make_policy=lambda name, env, config, seed: make_beam_policy(name, env, config.baselines, seed),
        complementary_delay_plot=False,
        section="beam",
        own_features=own_feature_names,
        shared_features=lambda section: SHARED_FEATURES,
    ),
}
