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
from hodt.files import check_memory
from hodt.models.decision_transformer import DecisionTransformer, DTConfig


def dt_config(model: ModelConfig, num_actions: int, own_features: int, shared_features: int,
              max_neighbors: int, max_slots: int) -> DTConfig:
    """The network's shape: the sizes from ``model``, the input and output sizes from the data."""
    return DTConfig(
        num_actions=num_actions, own_features=own_features, shared_features=shared_features,
        max_neighbors=max_neighbors, context=model.context, max_slots=max_slots, d_model=model.d_model,
        n_layer=model.n_layer, n_head=model.n_head, dropout=model.dropout,
    )


def new_model(config: Config, shape: DTConfig) -> DecisionTransformer:
    """A freshly initialized DT of ``shape``, seeded by ``pretrain.seed``; its feature scaler is
    still unfitted."""
    torch.manual_seed(config.pretrain.seed)
    return DecisionTransformer(shape)


def parameter_count(shape: DTConfig) -> int:
    """Parameters of a DT of ``shape``, counted on the meta device (nothing is allocated) for one
    and two blocks, the blocks being alike: building a very deep model would take minutes."""

    def count(blocks: int) -> int:
        with torch.device("meta"):
            model = DecisionTransformer(dataclasses.replace(shape, n_layer=blocks))
        return sum(parameter.numel() for parameter in model.parameters())

    one = count(1)
    return one + (shape.n_layer - 1) * (count(2) - one)


def activation_bytes(shape: DTConfig, batch: int) -> int:
    """What autograd keeps for one backward pass through ``batch`` windows (float32): per token
    and block about 17 d_model values (the block's input, q, k, v, the attention output, the MLP's
    4 d_model before and after its activation, the norms) and two n_head x tokens attention rows;
    the embeddings' inputs and outputs besides."""
    tokens = 3 * shape.context
    block = tokens * (17 * shape.d_model + 2 * shape.n_head * tokens)
    embedding = tokens * 4 * shape.d_model + shape.context * shape.x_dim
    return 4 * batch * (shape.n_layer * block + embedding)


def check_training_memory(shape: DTConfig, batch: int, batch_field: str, weight_copies: int) -> None:
    """Refuse, before anything is allocated, training that does not fit in the available memory:
    the weights (``weight_copies`` of them: the actor, its targets, its references), their
    gradients and AdamW moments, and the activations of a ``batch``; the advice names the field
    whose term is the larger."""
    parameters = parameter_count(shape)
    state = 4 * parameters * (3 + weight_copies)
    activations = activation_bytes(shape, batch)
    lower = batch_field if activations >= state else "model.d_model or model.n_layer"
    check_memory(state + activations, f"training a decision transformer of {parameters:,} parameters on "
                 f"batches of {batch} windows", f"lower {lower}")


def save_policy(model: DecisionTransformer, path: Path, target_return: float, scenario: str,
                dataset_policy: str, config: Config, stage: str = "pretrained",
                dataset_average_return: float | None = None) -> None:
    """The actor alone, with what ``hodt evaluate`` needs: target return, scenario, config."""
    save({"model_config": dataclasses.asdict(model.config), "state_dict": model.state_dict(),
          "target_return": target_return, "scenario": scenario, "dataset_policy": dataset_policy,
          "stage": stage, "dataset_average_return": dataset_average_return,
          "config": json.dumps(configuration.to_dict(config))}, path)


def policy_info(path: Path) -> dict:
    """What a ``model.pt`` holds besides its weights (scenario, target return, config, ...)."""
    state = load(path)
    del state["state_dict"]
    return state


def _shape(saved: dict, path: Path) -> DTConfig:
    """The network shape a model.pt records; a retired field at the value hodt keeps is dropped."""
    retired = {key: value for key, value in saved.items() if f"model.{key}" in configuration.RETIRED}
    configuration.check_retired({f"model.{key}": value for key, value in retired.items()}, str(path))
    return DTConfig(**{key: value for key, value in saved.items() if key not in retired})


def load_policy(path: Path) -> tuple[DecisionTransformer, dict]:
    """The actor of a ``model.pt`` (in eval mode) and the rest of the file."""
    state = load(path)
    model = DecisionTransformer(_shape(state["model_config"], path))
    model.load_state_dict(state["state_dict"])
    return model.eval(), state
