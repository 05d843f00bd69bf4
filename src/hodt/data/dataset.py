"""Offline datasets: what every agent could know, recorded while a baseline runs.

HDF5 schema (version 2), one file per dataset; N episodes, T slots, K agents:

    own            (N, T, K, F)      float32  O_k, raw units (features: attr own_features)
    neighbors      (N, T, K, Nn, Fs) float32  what each neighbor shares, by local index, 0-padded
    neighbor_mask  (N, K, Nn)        bool     which neighbor slots are real
    neighbor_index (N, K, Nn)        int16    global index of each neighbor (-1 padded); used only
                                              at training time (critics), never by the actor
    actions        (N, T, K)         int16    a_k
    rewards        (N, T, K)         float64  r_k (bits; negative)
    returns_to_go  (N, T, K)         float64  R_k(t) = sum_{l >= t} r_k(l)
    episode_returns(N, K)            float64  R_k(0)
    episodes       (N,)              int64    episode index within the seed's dataset stream
    labels         (N, T, K)         int16    optional: the teacher's own action where ``actions``
                                              holds a perturbed one (attr action_noise > 0)

Attributes: schema_version, scenario, policy, seed, purpose ("dataset"), slots, num_agents,
num_actions, own_features, shared_features, scenario_config (JSON of the resolved section),
action_noise (only with labels: epsilon of the perturbed teacher), hodt_version, checksum (SHA-256
over every array's bytes in name order, then every other attribute as sorted JSON: an edited
attribute fails it like an edited array).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from hodt.baselines.policy import NoisyTeacher
from hodt.config import Config
from hodt.errors import UserError
from hodt.files import atomic_path
from hodt.rollout import rollout

SCHEMA_VERSION = 2
ARRAYS = ("own", "neighbors", "neighbor_mask", "neighbor_index", "actions", "rewards",
          "returns_to_go", "episode_returns", "episodes")
OPTIONAL_ARRAYS = ("labels",)  # present only in a dataset a perturbed teacher played


@dataclass
class Dataset:
    own: np.ndarray
    neighbors: np.ndarray
    neighbor_mask: np.ndarray
    neighbor_index: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    returns_to_go: np.ndarray
    episode_returns: np.ndarray
    episodes: np.ndarray
    scenario: str
    policy: str
    seed: int
    num_actions: int
    own_features: tuple[str, ...]
    shared_features: tuple[str, ...]
    scenario_config: dict
    action_noise: float = 0.0  # epsilon of the perturbed teacher that played the episodes
    labels: np.ndarray | None = None  # (N, T, K) the teacher's actions, where action_noise > 0
    checksum: str = ""  # SHA-256 of the arrays and attributes, set when saved or loaded

    @property
    def targets(self) -> np.ndarray:
        """(N, T, K) the actions to imitate: the teacher's own (``labels``) where its played
        actions were perturbed, else the actions played."""
        return self.actions if self.labels is None else self.labels

    @property
    def shape(self) -> tuple[int, int, int]:
        """(episodes, slots, agents)"""
        return self.actions.shape

    def backlog(self) -> np.ndarray | None:
        """(N, T, K): the agent's bits queued after the slot's arrivals (the own feature
        ``backlog_bits``); None for a scenario without one."""
        if "backlog_bits" not in self.own_features:
            return None
        return self.own[..., self.own_features.index("backlog_bits")]

    def queued(self) -> np.ndarray:
        """(N, T, K) bool: the agent had packets queued after the slot's arrivals, so its action
        mattered (an empty queue is silent whatever the action); a scenario without a backlog
        counts every slot as queued."""
        backlog = self.backlog()
        return np.ones(self.shape, dtype=bool) if backlog is None else backlog > 0

    def top_quartile_return(self) -> float:
        """Mean of the top quartile of the dataset's episode returns: the DT's initial target.

        An episode's return is the mean over its agents of R_k(0), the quantity the learning
        curves plot. (Pooling the N K per-agent returns instead gave a target 10x above what most
        agents ever collect in power allocation, so their conditioning return-to-go left the data's
        range early in the episode; the medium DT scored 48.2 ms with it against 42.6 ms.)
        """
        returns = np.sort(self.episode_returns.mean(axis=1))
        return float(returns[int(np.floor(0.75 * returns.size)):].mean())


def collect(config: Config, scenario, policy_name: str, episodes: int, seed: int, device,
            on_slot: Callable[[int], None] | None = None, action_noise: float = 0.0) -> Dataset:
    """Run ``policy_name`` on ``episodes`` dataset episodes (batched) and record everything.

    ``action_noise`` > 0: the policy plays as a ``NoisyTeacher`` and its own choices are recorded
    as ``labels``."""
    scenario.check_method(policy_name, "policy")
    if not 0.0 <= action_noise <= 1.0:
        raise UserError(f"action noise must be within [0, 1], got {action_noise}")
    env = scenario.make_env(config, "dataset", seed, range(episodes), device)
    policy = scenario.make_policy(policy_name, env, config, seed)
    if action_noise > 0:
        policy = NoisyTeacher(policy, env, action_noise, seed)
    played = rollout(env, policy, on_slot, record_rows=episodes, keep_rewards=True)
    labels = None
    if action_noise > 0:
        labels = torch.stack(policy.labels).transpose(0, 1).cpu().numpy().astype(np.int16)
    rewards_t = played.rewards.permute(1, 0, 2).contiguous()  # (N, T, K)
    returns_to_go = rewards_t.flip(1).cumsum(1).flip(1)
    section = getattr(config, scenario.section)
    return Dataset(
        own=played.own.transpose(0, 1).contiguous().numpy(),
        neighbors=played.neighbors.transpose(0, 1).contiguous().numpy(),
        neighbor_mask=env.neighbor_mask.cpu().numpy(),
        neighbor_index=env.neighbor_index.cpu().numpy().astype(np.int16),
        actions=played.actions.transpose(0, 1).cpu().numpy().astype(np.int16),
        rewards=rewards_t.numpy(),
        returns_to_go=returns_to_go.numpy(),
        episode_returns=returns_to_go[:, 0].numpy(),
        episodes=np.arange(episodes, dtype=np.int64),
        scenario=scenario.name,
        policy=policy_name,
        seed=seed,
        num_actions=env.num_actions,
        own_features=tuple(scenario.own_features(section)),
        shared_features=tuple(scenario.shared_features(section)),
        scenario_config=dataclasses.asdict(section),
        action_noise=float(action_noise),
        labels=labels,
    )


def _plain(value):
    """An HDF5 attribute as the Python value it was written from (for a stable digest)."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    return value


def _checksum(arrays: dict[str, np.ndarray], attrs: dict) -> str:
    digest = hashlib.sha256()
    for name in ARRAYS + tuple(name for name in OPTIONAL_ARRAYS if name in arrays):
        array = np.ascontiguousarray(arrays[name])
        digest.update(name.encode())
        digest.update(str(array.dtype).encode())
        digest.update(str(array.shape).encode())
        digest.update(array.tobytes())
    declared = {key: _plain(value) for key, value in attrs.items() if key != "checksum"}
    digest.update(json.dumps(declared, sort_keys=True).encode())
    return digest.hexdigest()


def _attributes(dataset: Dataset) -> dict:
    from hodt import __version__

    attrs = {
        "schema_version": SCHEMA_VERSION, "scenario": dataset.scenario, "policy": dataset.policy,
        "seed": dataset.seed, "purpose": "dataset", "slots": dataset.shape[1],
        "num_agents": dataset.shape[2], "num_actions": dataset.num_actions,
        "own_features": json.dumps(list(dataset.own_features)),
        "shared_features": json.dumps(list(dataset.shared_features)),
        "scenario_config": json.dumps(dataset.scenario_config), "hodt_version": __version__,
    }
    if dataset.labels is not None:  # absent otherwise: an unperturbed dataset's bytes stay as they were
        attrs["action_noise"] = dataset.action_noise
    return attrs


def _arrays(dataset: Dataset) -> dict[str, np.ndarray]:
    arrays = {name: getattr(dataset, name) for name in ARRAYS}
    if dataset.labels is not None:
        arrays["labels"] = dataset.labels
    return arrays


def save(dataset: Dataset, path: Path) -> None:
    """Write atomically (temporary file, then rename).

    The HDF5 image is built in memory and written by Python: a full disk then fails one plain
    write, where HDF5 writing the file itself would leave a half-closed file behind."""
    arrays = _arrays(dataset)
    image = io.BytesIO()
    with h5py.File(image, "w") as f:
        for name, array in arrays.items():
            big = array.ndim >= 3
            compress = {"compression": "gzip", "compression_opts": 4, "shuffle": True} if big else {}
            f.create_dataset(name, data=array, **compress)
        attrs = _attributes(dataset)
        attrs["checksum"] = _checksum(arrays, attrs)
        f.attrs.update(attrs)
    with atomic_path(Path(path)) as tmp:
        tmp.write_bytes(image.getbuffer())
    dataset.checksum = attrs["checksum"]


def _read(path: Path) -> tuple[dict, dict]:
    """The attributes and arrays of the file at ``path``."""
    if path.is_dir():
        raise UserError(f"dataset {path} is a directory; give the .h5 file that `hodt collect --out` wrote")
    if not path.is_file():
        raise UserError(f"dataset {path} does not exist")
    try:
        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
            missing = [name for name in ARRAYS if name not in f]
            if missing:
                raise UserError(f"dataset {path} is missing {', '.join(missing)}; re-run hodt collect")
            return attrs, {name: f[name][()] for name in ARRAYS + OPTIONAL_ARRAYS if name in f}
    except UserError:
        raise
    except (OSError, KeyError, ValueError) as error:
        reason = " ".join(str(error).split())
        raise UserError(f"dataset {path} is not a readable hodt HDF5 file ({reason}); re-run hodt collect") \
            from None


def _check_shapes(path: Path, arrays: dict, attrs: dict) -> None:
    N, T, K = arrays["actions"].shape
    expected = {"own": (N, T, K), "neighbors": (N, T, K), "rewards": (N, T, K),
                "returns_to_go": (N, T, K), "episode_returns": (N, K), "neighbor_mask": (N, K),
                "neighbor_index": (N, K), "episodes": (N,)}
    if "labels" in arrays:
        expected["labels"] = (N, T, K)
    for name, prefix in expected.items():
        if arrays[name].shape[: len(prefix)] != prefix:
            raise UserError(f"dataset {path}: {name} has shape {arrays[name].shape}, expected {prefix}+...")
    if attrs.get("slots") != T or attrs.get("num_agents") != K:
        raise UserError(f"dataset {path}: attributes say {attrs.get('slots')} slots x "
                        f"{attrs.get('num_agents')} agents, arrays hold {T} x {K}")


def load(path: Path, scenario: str | None = None) -> Dataset:
    """Read and validate a dataset; any mismatch or corruption is a one-line ``UserError``."""
    path = Path(path)
    attrs, arrays = _read(path)
    version = attrs.get("schema_version")
    if version != SCHEMA_VERSION:
        raise UserError(f"dataset {path} has schema version {version}, this hodt reads version "
                        f"{SCHEMA_VERSION}; re-run hodt collect")
    if scenario is not None and attrs.get("scenario") != scenario:
        raise UserError(f"dataset {path} is for scenario {attrs.get('scenario')!r}, not {scenario!r}")
    _check_shapes(path, arrays, attrs)
    if _checksum(arrays, attrs) != attrs.get("checksum"):
        raise UserError(f"dataset {path} fails its checksum (corrupt or edited); re-run hodt collect")
    try:
        return Dataset(
            **arrays, scenario=str(attrs["scenario"]), policy=str(attrs["policy"]), seed=int(attrs["seed"]),
            num_actions=int(attrs["num_actions"]), own_features=tuple(json.loads(attrs["own_features"])),
            shared_features=tuple(json.loads(attrs["shared_features"])),
            scenario_config=json.loads(attrs["scenario_config"]), checksum=str(attrs["checksum"]),
            action_noise=float(attrs.get("action_noise", 0.0)),
        )
    except (KeyError, TypeError, ValueError) as error:  # json.JSONDecodeError is a ValueError
        raise UserError(f"dataset {path} has a missing or malformed attribute ({error}); "
                        "re-run hodt collect") from None
