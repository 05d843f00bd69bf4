"""The registry of scenarios: how to build each simulator and its baselines by name, and the
config defaults each scenario brings (the layer between the preset and the user's ``--set``)."""

from __future__ import annotations

import operator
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

# the stages of a reproduction's decision transformers
DT_METHODS = ("dt_pretrained_expert", "dt_finetuned_expert", "dt_pretrained_medium", "dt_finetuned_medium")

DT_LABELS = {
    "dt_pretrained_expert": "DT pretrained (Expert)",
    "dt_finetuned_expert": "DT fine-tuned (Expert)",
    "dt_pretrained_medium": "DT pretrained (Medium)",
    "dt_finetuned_medium": "DT fine-tuned (Medium)",
}


@dataclass(frozen=True)
class Claim:
    text: str
    method: str  # ours = mean(method) / mean(reference) - 1
    reference: str | tuple[str, ...]  # a tuple: the best (lowest) of these; for `method`, the worst DT
    holds_if: str  # "<", "<=", ">" or ">=" against `bound`; "below" and "beats" are strict
    bound: float
    primary: bool = False  # one of the paper's headline claims

    def methods(self, present) -> tuple[str, ...]:
        """The methods on the claim's left side among ``present``: every DT there for
        ``worst_dt``."""
        return tuple(m for m in DT_METHODS if m in present) if self.method == "worst_dt" else (self.method,)

    def applies(self, present) -> bool:
        """Whether a set of scored methods has everything the claim compares."""
        references = self.reference if isinstance(self.reference, tuple) else (self.reference,)
        compared = (*self.methods(present), *references)
        return bool(self.methods(present)) and all(m in present for m in compared)

    def relative(self, means: dict[str, float | None]) -> float | None:
        values = [means.get(m) for m in self.methods(means)]
        references = [
            means.get(r) for r in (self.reference if isinstance(self.reference, tuple) else (self.reference,))
        ]
        if not values or any(v is None for v in values + references):
            return None
        return max(values) / min(references) - 1.0

    def compare(self, value: float) -> bool:
        """Whether a relative change ``value`` is on the claim's side of its bound."""
        return _COMPARE[self.holds_if](value, self.bound)

    def holds(self, relative: float | None) -> bool:
        return relative is not None and self.compare(relative)


_COMPARE = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge}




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
    # the paper's table of this scenario (method -> mean, p90, p99 delay in ms) and its name there,
    # and the claims its evaluation makes; a scenario the paper does not have leaves them empty
    paper_table: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    paper_table_name: str = ""
    claims: tuple[Claim, ...] = ()
    labels: dict[str, str] = field(default_factory=dict)  # how reports name its methods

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


# the paper's Table II (power allocation): mean, 90th and 99th percentile delay (ms)
POWER_TABLE = {
    "full_power": (96.4, 273.2, 1029.2),
    "random_power": (468.2, 1984.5, 5362.8),
    "itlinq": (104.1, 210.2, 1501.6),
    "wmmse": (30.5, 72.4, 151.7),
    "delayed_wmmse": (44.1, 109.7, 252.3),
    "dt_pretrained_expert": (31.8, 77.3, 182.6),
    "dt_finetuned_expert": (31.8, 77.3, 182.6),
    "dt_pretrained_medium": (44.8, 110.3, 252.0),
    "dt_finetuned_medium": (37.0, 84.1, 221.7),
}

POWER_CLAIMS = (
    Claim("DT pretrained (Expert) within 10% of ideal WMMSE", "dt_pretrained_expert", "wmmse", "<=", 0.10,
          primary=True),
    Claim("DT pretrained (Medium) within 10% of delayed WMMSE", "dt_pretrained_medium", "delayed_wmmse",
          "<=", 0.10),
    Claim("fine-tuning does not degrade the expert policy (within 3%)", "dt_finetuned_expert",
          "dt_pretrained_expert", "<=", 0.03),
    Claim("fine-tuning improves the medium policy beyond its teacher (at least 10% below delayed WMMSE)",
          "dt_finetuned_medium", "delayed_wmmse", "<=", -0.10, primary=True),
    Claim("fine-tuned (Medium) below pretrained (Medium)", "dt_finetuned_medium", "dt_pretrained_medium",
          "<", 0.0, primary=True),
    # ITLinQ on the previous slot's gains: the information the medium chain acts on
    Claim("every DT variant beats full power, delayed ITLinQ and random power", "worst_dt",
          ("full_power", "delayed_itlinq", "random_power"), "<", 0.0),
    Claim("every DT variant beats the genie ITLinQ (current global gains)", "worst_dt", "itlinq", "<", 0.0),
)

POWER_LABELS = {
    "full_power": "full power",
    "random_power": "random power",
    "itlinq": "ITLinQ",
    "delayed_itlinq": "delayed ITLinQ",
    "itlinq_own_snr": "ITLinQ (own SNR)",
    "wmmse": "ideal WMMSE (Expert)",
    "delayed_wmmse": "delayed WMMSE (Medium)",
}

# the paper's Table III (beamforming); its "ideal WMMSE (Expert)" row is the coordinate-descent expert
BEAM_TABLE = {
    "random": (3097.8, 6241.9, 7324.9),
    "max_gain": (76.2, 186.4, 344.3),
    "coordinate_descent": (17.6, 53.8, 121.5),
    "dt_pretrained_expert": (31.6, 86.1, 184.4),
    "dt_finetuned_expert": (31.6, 86.1, 184.4),
    "dt_pretrained_medium": (82.7, 204.2, 363.3),
    "dt_finetuned_medium": (49.5, 113.4, 291.4),
}

BEAM_CLAIMS = (
    Claim("DT pretrained (Medium) within 15% of max-gain", "dt_pretrained_medium", "max_gain", "<=", 0.15),
    Claim("fine-tuning improves the medium policy beyond its teacher (at least 25% below max-gain)",
          "dt_finetuned_medium", "max_gain", "<=", -0.25, primary=True),
    Claim("fine-tuning does not degrade the expert policy (within 3%)", "dt_finetuned_expert",
          "dt_pretrained_expert", "<=", 0.03),
    Claim("fine-tuned (Medium) below pretrained (Medium)", "dt_finetuned_medium", "dt_pretrained_medium",
          "<", 0.0, primary=True),
    Claim("DT pretrained (Expert) stays above the centralized expert (the partial-information gap)",
          "dt_pretrained_expert", "coordinate_descent", ">", 0.0),
)

BEAM_LABELS = {
    "random": "random",
    "max_gain": "max-gain (Medium)",
    "coordinate_descent": "coordinate descent (Expert)",
    "exhaustive": "exhaustive search",
}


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
        # at the paper preset, the best start and the fine-tuning that keeps it (docs/finetuning.md,
        # the second experiment): a polished, perturbed teacher's data, a capped and extrapolated
        # target, backlog-weighted imitation, hierarchical decoding; a paired test on delay over
        # 4 validations x 16 episodes inside the 200
        preset_defaults={"paper": {
            "reproduce.dataset_polish_sweeps": 10,
            "reproduce.dataset_action_noise": 0.2,
            "model.decoding": "hierarchical",
            "model.silence_threshold": 0.8,
            "model.cap_return_to_go": True,
            "model.extrapolate_return_to_go": True,
            "pretrain.loss_weighting": "backlog",
            "finetune.selection_rule": "paired",
            "finetune.validation_cost": "delay",
            "finetune.iterations": 136,
            "finetune.validate_every": 46,
            "finetune.validation_episodes": 16,
        }},
        datasets={"expert": "wmmse", "medium": "delayed_wmmse"},
        dataset_episodes={"paper": 40, "quick": 8},
        condition_fields=("rings", "traffic.arrival_rate_pps", "channel"),
        episode_bytes=lambda config: simulator_bytes(config.power, 1),
        # random power and the original's own-SNR ITLinQ add nothing to a study
        study_baselines=("full_power", "itlinq", "delayed_itlinq", "wmmse", "delayed_wmmse"),
        paper_table=POWER_TABLE,
        paper_table_name="Table II",
        claims=POWER_CLAIMS,
        labels=POWER_LABELS,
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
        paper_table=BEAM_TABLE,
        paper_table_name="Table III",
        claims=BEAM_CLAIMS,
        labels=BEAM_LABELS,
    ),
}


def get(name: str) -> Scenario:
    """The registered scenario ``name``; an unknown name is a one-line ``UserError``."""
    if name not in SCENARIOS:
        raise UserError(f"unknown scenario {name!r}; expected one of {', '.join(SCENARIOS)}")
    return SCENARIOS[name]


def label(method: str) -> str:
    """How reports name ``method``: a DT stage's label, a registered scenario's, else the name."""
    for labels in (DT_LABELS, *(scenario.labels for scenario in SCENARIOS.values())):
        if method in labels:
            return labels[method]
    return method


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
                "n_layer", "n_head")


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
            "n_head": model.n_head, "max_slots": section.traffic.slots}
