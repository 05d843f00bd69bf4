"""Where a fine-tuning run starts: a pretrained run's policy (with the offline dataset its anchors
come from), or a randomly initialized one trained from scratch."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hodt import checkpoint, files
from hodt import config as configuration
from hodt.baselines.policy import UniformRandom
from hodt.config import Config
from hodt.data.dataset import Dataset
from hodt.data.dataset import load as load_dataset
from hodt.errors import UserError
from hodt.models.decision_transformer import DecisionTransformer, DTConfig
from hodt.models.io import check_training_memory, dt_config, load_policy, new_model
from hodt.rollout import rollout
from hodt.scenarios import SCENARIOS
from hodt.scenarios import get as get_scenario
from hodt.train.episodes import episode_arrays, returns_to_go


@dataclass
class Source:
    """Where a run starts: the actor, its scenario, the config with the pretrained run's network
    sections, the offline data for the anchors, and what identifies the start in config.json."""

    model: DecisionTransformer
    scenario_name: str
    config: Config
    identity: dict
    initial_target: float
    dataset: Dataset | None = None
    dataset_return: float | None = None
    first_episode: dict | None = None  # from scratch: the uniform-random episode the scaler was fitted on

    @property
    def stage(self) -> str:
        return "scratch" if self.first_episode is not None else "finetuned"


def load_source(
    config: Config,
    pretrained: Path | None,
    scratch_scenario: str | None,
    dataset_path: Path | None,
    moved: dict,
) -> Source:
    """The start of a run from ``pretrained`` or from scratch on ``scratch_scenario`` (exactly one)."""
    if (pretrained is None) == (scratch_scenario is None):
        raise UserError("give either a pretrained run or a scenario to train from scratch")
    if pretrained is not None:
        return from_pretrained(config, Path(pretrained), dataset_path, moved)
    return from_scratch(config, scratch_scenario)


def source_dataset(run: Path) -> Path:
    """The offline dataset a run's policy descends from: a pretraining run's own, or, for a
    fine-tuned run, that of the run it was fine-tuned from, followed back to its pretraining."""
    seen = set()
    while True:
        identity = checkpoint.read_identity(run)
        if "dataset" in identity:
            return Path(identity["dataset"])
        start = identity.get("source", {}).get("pretrained")  # a fine-tuned run's start
        if start is None or str(run) in seen:
            raise UserError(
                f"{Path(run) / 'config.json'} names no dataset and no pretrained run; pass --dataset"
            )
        seen.add(str(run))
        run = Path(start)


def moved_conditions(config: Config, scenario_name: str, moved: dict) -> Config:
    """``config`` with the network conditions ``moved`` (dotted paths of the scenario's
    ``condition_fields``, e.g. ``power.rings``) set."""
    scenario = SCENARIOS[scenario_name]
    allowed = {f"{scenario.section}.{name}" for name in scenario.condition_fields}
    for path, value in moved.items():
        if path not in allowed:
            raise UserError(
                f"fine-tuning from a pretrained run can move {', '.join(sorted(allowed))}, "
                f"not {path}: the others are the pretrained model's"
            )
        config = configuration.override(config, path, value)
    configuration.validate(config)
    return config


def from_pretrained(config: Config, pretrained: Path, dataset_path: Path | None, moved: dict) -> Source:
    """The policy of a ``hodt pretrain`` run; the network, the scenario and the model are its own,
    but for the conditions ``moved``, and everything else comes from ``config``."""
    model, state = load_policy(pretrained / "model.pt")
    saved = configuration.from_dict(type(config), json.loads(state["config"]))
    scenario_name = state["scenario"]
    section = SCENARIOS[scenario_name].section
    config = dataclasses.replace(
        config, model=saved.model, pretrain=saved.pretrain, **{section: getattr(saved, section)}
    )
    config = moved_conditions(config, scenario_name, moved)
    check_actor_memory(model.config, config)
    identity = {
        "pretrained": str(pretrained),
        "pretrained_model_sha256": files.file_sha256(pretrained / "model.pt"),
        "dataset_policy": state["dataset_policy"],
        **({"moved": dict(moved)} if moved else {}),
    }
    dataset = None
    if config.finetune.anchor_episodes > 0:
        dataset = _anchor_dataset(pretrained, dataset_path, scenario_name)
        identity["dataset_checksum"] = dataset.checksum
    dataset_return = (
        float(dataset.episode_returns.mean())
        if dataset is not None
        else float(state.get("dataset_average_return", np.nan))
    )
    return Source(
        model, scenario_name, config, identity, float(state["target_return"]), dataset, dataset_return
    )


def _anchor_dataset(pretrained: Path, dataset_path: Path | None, scenario_name: str) -> Dataset:
    """The offline dataset the anchors come from: ``dataset_path``, or the pretrained run's."""
    if dataset_path is None:
        dataset_path = source_dataset(pretrained)
    if not Path(dataset_path).is_file():
        raise UserError(
            f"anchor episodes need the offline dataset; {dataset_path} does not exist "
            "(pass --dataset, or --set finetune.anchor_episodes=0)"
        )
    return load_dataset(Path(dataset_path), scenario_name)


def check_actor_memory(shape: DTConfig, config: Config) -> None:
    """The actor's training (``check_training_memory``): its weights, its target, its trust
    region's reference and the best validated policy kept besides."""
    copies = 3 + (config.finetune.lambda_kl > 0)
    check_training_memory(shape, config.finetune.batch_size, "finetune.batch_size", weight_copies=copies)


def from_scratch(config: Config, scenario_name: str) -> Source:
    """A randomly initialized DT sized for the scenario, its feature scaler fitted on one
    uniform-random episode (online data: it enters the replay buffer and the interaction budget)."""
    env = get_scenario(scenario_name).make_env(config, "exploration", config.finetune.seed, [0], "cpu")
    played = rollout(env, UniformRandom(env, config.finetune.seed), record_rows=1, keep_rewards=True)
    arrays = episode_arrays(played, None, 0)
    T, K, F = arrays["own"].shape
    *_, neighbors, shared = arrays["neighbors"].shape
    shape = dt_config(config.model, env.num_actions, F, shared, neighbors, T)
    check_actor_memory(shape, config)
    model = new_model(config, shape)
    mask = arrays["neighbor_mask"][None].expand(T, K, -1)
    rewards = arrays["rewards"]
    model.scaler.fit(arrays["own"], arrays["neighbors"][mask], rewards.sum(0)[None], returns_to_go(rewards))
    initial_target = float(rewards.sum(0).double().mean())
    identity = {"scratch": scenario_name, "dataset_policy": "scratch"}
    return Source(model, scenario_name, config, identity, initial_target, first_episode=arrays)
