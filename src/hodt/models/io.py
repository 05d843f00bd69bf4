"""Building a decision transformer from the config, and saving or loading a trained policy.

``model.pt`` holds the actor alone (weights, its ``DTConfig``) and what scoring it needs: the
target return, the scenario, the behavior policy of its dataset, the resolved config. It is a
tensors-and-plain-Python checkpoint read with ``weights_only=True``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch

from hodt import config as configuration
from hodt.checkpoint import load, save
from hodt.config import Config, ModelConfig
from hodt.models.decision_transformer import DecisionTransformer, DTConfig


def dt_config(model: ModelConfig, num_actions: int, own_features: int, shared_features: int,
              max_neighbors: int, max_slots: int) -> DTConfig:
    """The network's shape: the sizes from ``model``, the input and output sizes from the data."""
    return DTConfig(
        num_actions=num_actions, own_features=own_features, shared_features=shared_features,
        max_neighbors=max_neighbors, context=model.context, max_slots=max_slots, d_model=model.d_model,
        n_layer=model.n_layer, n_head=model.n_head, dropout=model.dropout, action_head=model.action_head,
    )


def new_model(config: Config, num_actions: int, own_features: int, shared_features: int,
              max_neighbors: int, max_slots: int) -> DecisionTransformer:
    """A freshly initialized DT, seeded by ``pretrain.seed``; its feature scaler is still unfitted."""
    shape = dt_config(config.model, num_actions, own_features, shared_features, max_neighbors, max_slots)
    torch.manual_seed(config.pretrain.seed)
    return DecisionTransformer(shape)


def save_policy(model: DecisionTransformer, path: Path, target_return: float, scenario: str,
                dataset_policy: str, config: Config, stage: str = "pretrained",
                dataset_average_return: float | None = None) -> None:
    """The actor alone, with what ``hodt evaluate`` needs: target return, scenario, config."""
    save({"model_config": dataclasses.asdict(model.config), "state_dict": model.state_dict(),
          "target_return": target_return, "scenario": scenario, "dataset_policy": dataset_policy,
          "stage": stage, "dataset_average_return": dataset_average_return,
          "config": json.dumps(configuration.to_dict(config))}, path)


def load_policy(path: Path) -> tuple[DecisionTransformer, dict]:
    """The actor of a ``model.pt`` (in eval mode) and the rest of the file."""
    state = load(path)
    model = DecisionTransformer(DTConfig(**state["model_config"]))
    model.load_state_dict(state["state_dict"])
    return model.eval(), state
