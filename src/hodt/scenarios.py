"""The registry of scenarios: how to build each simulator and its baselines by name, and the
config defaults each scenario brings (the layer between the preset and the user's ``--set``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from hodt import config as configuration
from hodt.baselines.beam import BEAM_INFORMATION, BEAM_METHODS, make_beam_policy
from hodt.baselines.power import POWER_INFORMATION, POWER_METHODS, make_power_policy
from hodt.config import Config
from hodt.envs.beam import SHARED_FEATURES, BeamEnv, own_feature_names
from hodt.envs.power import OWN_FEATURES, PowerEnv, simulator_bytes
from hodt.errors import UserError
from hodt.figures import beam_deployment

# what a decision transformer reads: its own and its neighbors' observations X_k
DT_INFORMATION = "local"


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
    defaults: dict[str, Any] = field(default_factory=dict)  # dotted config overrides of this scenario
    # what each method reads: "genie" (the current slot's global state), "delayed" (the previous
    # slot's global state) or "local" (its own and its neighbors' measurements only); a decision
    # transformer reads DT_INFORMATION
    information: dict[str, str] = field(default_factory=dict)
    # overrides of this scenario under one preset only (preset -> dotted overrides)
    preset_defaults: dict[str, dict[str, Any]] = field(default_factory=dict)
    # figures of the scenario's own beside the delay plot of `hodt baselines`: file name ->
    # (config, evaluation seed, path) -> None
    figures: dict[str, Callable] = field(default_factory=dict)
    # the behavior policies of the offline datasets `hodt reproduce` collects, and their episodes
    # per preset (the paper's counts, Sec. IV-A and IV-B)
    datasets: dict[str, str] = field(default_factory=dict)  # quality (expert, medium) -> method
    dataset_episodes: dict[str, int] = field(default_factory=lambda: {"paper": 10})
    # fields of the section a trained policy can move to without changing its shape (the network's
    # size, the load): `hodt finetune --from` and `hodt study` may set them
    condition_fields: tuple[str, ...] = ()
    # estimated peak memory (bytes) of one episode of the simulator, which scoring batches by
    # (``evaluation.batch_gib``); None: small enough to play every episode together
    episode_bytes: Callable | None = None  # (config) -> int
    # the baselines `hodt study` scores beside the DTs (empty: every method)
    study_baselines: tuple[str, ...] = ()

    def layer(self, preset: str) -> dict[str, Any]:
        """This scenario's config layer under ``preset``: its defaults and its datasets."""
        datasets = {f"reproduce.{quality}_policy": method for quality, method in self.datasets.items()}
        episodes = self.dataset_episodes.get(preset, self.dataset_episodes["paper"])
        return {**self.defaults, **self.preset_defaults.get(preset, {}), **datasets,
                "reproduce.dataset_episodes": episodes}

    def check_method(self, name: str, what: str = "method") -> str:
        """``name`` when it is one of the scenario's methods, else a one-line ``UserError``
        naming ``what`` was asked for (a method, a policy, a config field)."""
        if name not in self.methods:
            expected = ", ".join(self.methods)
            raise UserError(f"unknown {what} {name!r} for {self.name}; expected one of {expected}")
        return name

    @property
    def studied_baselines(self) -> tuple[str, ...]:
        """The baselines `hodt study` scores: ``study_baselines``, or every method."""
        return self.study_baselines or self.methods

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
        information=POWER_INFORMATION,
        make_policy=lambda name, env, config, seed: make_power_policy(name, env, config.baselines, seed),
        complementary_delay_plot=True,
        section="power",
        own_features=lambda section: OWN_FEATURES,
        shared_features=lambda section: OWN_FEATURES,
        # the trust region, the team reward and a stronger RL term fine-tune best (docs/finetuning.md)
        defaults={
            "finetune.lambda_kl": 1.0,
            "finetune.lambda_rl": 6.0,
            "finetune.critic_reward_scope": "team",
            "finetune.kl_reference": "selected",
        },
        datasets={"expert": "wmmse", "medium": "delayed_wmmse"},
        dataset_episodes={"paper": 40, "quick": 8},
        condition_fields=("rings", "traffic.arrival_rate_pps", "channel"),
        episode_bytes=lambda config: simulator_bytes(config.power, 1),
        # random power and the original's own-SNR ITLinQ add nothing to a study
        study_baselines=("full_power", "itlinq", "delayed_itlinq", "wmmse", "delayed_wmmse"),
    ),
    "beam": Scenario(
        name="beam",
        make_env=_beam_env,
        methods=BEAM_METHODS,
        information=BEAM_INFORMATION,
        make_policy=lambda name, env, config, seed: make_beam_policy(name, env, config.baselines, seed),
        complementary_delay_plot=False,
        section="beam",
        own_features=own_feature_names,
        shared_features=lambda section: SHARED_FEATURES,
        # a near-deterministic max-gain policy needs a stronger RL term; 8 validation episodes make
        # the selection more than noise, so fewer policies are validated (docs/finetuning.md)
        # a lighter transformer, as in the paper: 64 x 2 imitates the expert as well as 128 x 3 on
        # the development episodes (docs/model.md)
        defaults={
            "model.d_model": 64,
            "model.n_layer": 2,
            "finetune.lambda_rl": 5.0,
            "finetune.validation_episodes": 8,
            "finetune.validate_every": 40,
        },
        # 160 exploratory + 5 validations x 8 episodes = the paper's 200 episodes
        preset_defaults={"paper": {"finetune.iterations": 160}},
        figures={"deployment.png": lambda config, seed, path: beam_deployment(config.beam, seed, path)},
        datasets={"expert": "coordinate_descent", "medium": "max_gain"},
        dataset_episodes={"paper": 10, "quick": 4},
        condition_fields=("traffic.arrival_rate_pps",),
        study_baselines=("max_gain", "coordinate_descent"),  # exhaustive search and random add nothing
    ),
}


def get(name: str) -> Scenario:
    """The registered scenario ``name``; an unknown name is a one-line ``UserError``."""
    if name not in SCENARIOS:
        raise UserError(f"unknown scenario {name!r}; expected one of {', '.join(SCENARIOS)}")
    return SCENARIOS[name]


def config_layers(preset: str = "paper", overrides: dict[str, Any] | None = None,
                  scenario: str | None = None, algorithm: str = "hodt") -> list[tuple[str, dict[str, Any]]]:
    """The named config layers (preset, the scenario's defaults, the algorithm, the overrides)."""
    defaults = get(scenario).layer(preset) if scenario is not None else None
    return configuration.layers(preset, overrides, defaults, scenario or "", algorithm)


def load_config(preset: str = "paper", overrides: dict[str, Any] | None = None,
                scenario: str | None = None, algorithm: str = "hodt") -> Config:
    """The resolved, validated config: the preset, then ``scenario``'s defaults, then the
    algorithm's switches (``hodt.config.ALGORITHMS``), then the overrides."""
    return configuration.resolve(config_layers(preset, overrides, scenario, algorithm))[0]


# the fields of a decision transformer's DTConfig that a trained policy's weights fix
SHAPE_FIELDS = ("num_actions", "own_features", "shared_features", "max_neighbors", "context", "d_model",
                "n_layer", "n_head", "action_head")


def policy_shape(config: Config, scenario_name: str) -> dict[str, Any]:
    """The shape of a decision transformer trained on ``scenario_name`` under ``config``: the
    ``SHAPE_FIELDS`` (input and output sizes read off one episode's first observation, the sizes
    of ``config.model``) and ``max_slots``, the episode length its slot embedding covers."""
    scenario = get(scenario_name)
    env = scenario.make_env(config, "evaluation", 0, [0], "cpu")
    observation = env.reset()
    *_, neighbors, shared = observation.neighbors.shape
    model = config.model
    section = getattr(config, scenario.section)
    return {"num_actions": env.num_actions,
            "own_features": observation.own.shape[-1], "shared_features": shared, "max_neighbors": neighbors,
            "context": model.context, "d_model": model.d_model, "n_layer": model.n_layer,
            "n_head": model.n_head, "action_head": model.action_head, "max_slots": section.traffic.slots}
