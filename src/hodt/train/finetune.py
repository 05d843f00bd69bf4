"""Online fine-tuning of a pretrained decision transformer (paper Sec. II-C, II-D), or online
training from scratch.

One iteration of ``finetune`` (``OnlineRun.iteration``):
  1. **collect**: one batched rollout, with the KV-cache path and the current return target, of
     the exploratory episode (fresh channel and traffic, exploration on), the common evaluation
     episode(s) and, every ``validate_every`` iterations, the validation episodes (both greedy);
     the exploratory episode, relabelled with its realized returns-to-go, enters the replay buffer;
  2. **validate and select**: on a validated iteration, the validation score of the policy that
     just played; the best policy so far is kept, before this iteration's updates change it (with
     ``kl_reference = selected`` the KL trust region is recentred on it before those updates);
  3. **critic and actor updates**: ``actor_steps`` times, ``critic_steps_per_actor_step`` critic
     updates (TD onto the target critics and the target actor), then one actor update with the
     hybrid loss; each update is followed by a Polyak step of its target network. During the
     critic warm-up the actor is frozen, and lambda_RL then ramps linearly from 0. The
     cross-entropy imitates the actions the policy chose and the anchors' actions, not the
     exploratory ones (``imitate_exploration``); the critics learn from every action;
  4. **log and checkpoint**.

Row i of metrics.jsonl holds the collection of iteration i and the evaluation of the policy that
collected it (after i - 1 iterations of updates). The evaluation episode never enters the replay
buffer, the return target, any update or the model selection.

Model selection: validation episodes have their own seed purpose (disjoint from evaluation and
exploration by construction). With ``select_on_validation``, model.pt is the policy with the best
validation score over the validated policies (the pretrained one first, then every
``validate_every`` iterations) and the last one.
``validation_criterion`` scores the mean return, or the per-episode return relative to the run's
first policy, averaged. summary.json holds the scores of the kept policy ("final"), of the last
policy ("last"), which was kept ("selected"), and every episode played in the network
("online_episodes": validation episodes count, since they steer the selection).

The return target starts at the pretrained policy's (the dataset's top-quartile episode return,
Sec. II-B) and, with ``running_max_target``, becomes the running maximum of the exploratory
episodes' returns; an episode's return is the mean over its agents of R_k(0) throughout.

Run folder: config.json, metrics.jsonl, checkpoint.pt (networks, target networks, optimizers,
target, RNG, selection; every ``checkpoint_every`` iterations and at the end), replay/ (the
online episodes of the buffer, one file per iteration), model.pt (the kept actor, loadable by
``hodt evaluate``; rewritten at every checkpoint with the policy kept so far, so that an
unfinished run has one), last/model.pt (the last actor, when validation kept an earlier one),
snapshots/iteration_NNNN/model.pt (with ``snapshots``, the actor after each checkpoint's iteration,
loadable by ``hodt evaluate --run``: a selection rule can be replayed on them without retraining),
learning_curve.png, summary.json.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.progress import Progress

from hodt import checkpoint, files
from hodt import config as configuration
from hodt.baselines.policy import LocalPolicy, UniformRandom
from hodt.config import Config
from hodt.data.dataset import Dataset
from hodt.data.dataset import load as load_dataset
from hodt.data.replay import Batch, Episode, ReplayBuffer
from hodt.envs.seeding import stream_seed
from hodt.envs.traffic import PacketDelays
from hodt.errors import UserError
from hodt.evaluate.delays import delay_stats
from hodt.evaluate.scoring import evaluate_model, validation_returns
from hodt.figures import learning_curve
from hodt.files import write_json, write_text
from hodt.metrics import MetricsLog
from hodt.models.critic import TwinCritics, polyak_update
from hodt.models.decision_transformer import DecisionTransformer, DTConfig
from hodt.models.dt_policy import DecisionTransformerPolicy, rollout_threads
from hodt.models.io import check_training_memory, dt_config, load_policy, new_model, save_policy
from hodt.progress import stage_progress
from hodt.rollout import EpisodeResult, rollout
from hodt.scenarios import SCENARIOS
from hodt.train.exploration import NeighborhoodExploration
from hodt.train.losses import critic_regression, hybrid_actor_loss, td_target


class ExploringPolicy(LocalPolicy):
    """The actor on every row; the first ``explore_rows`` rows get the exploration process on top.
    The transformer's history records the played action; ``exploring`` logs, slot by slot, which
    agents played an exploratory action."""

    def __init__(self, actor: DecisionTransformerPolicy, explore_rows: int, make_exploration):
        self.actor = actor
        self.explore_rows = explore_rows
        self.make_exploration = make_exploration  # called at the start of the episode
        self.exploration: NeighborhoodExploration | None = None
        self.explored = 0
        self.exploring: list[torch.Tensor] = []  # per slot (E, K) bool, on the CPU

    def act(self, observation):
        actions = self.actor.act(observation)
        if observation.slot == 0:
            self.exploration = self.make_exploration()
            self.exploring = []
        exploring = torch.zeros(actions.shape, dtype=torch.bool, device=actions.device)
        if self.exploration is not None and self.explore_rows:
            rows = slice(0, self.explore_rows)
            explored, exploring[rows] = self.exploration(actions[rows])
            actions = torch.cat([explored, actions[self.explore_rows :]])
            self.explored += int(exploring.sum())
            self.actor.played(actions)
        self.exploring.append(exploring.cpu())
        return actions

    def record(self, reward):
        self.actor.record(reward)


def returns_to_go(rewards: torch.Tensor) -> torch.Tensor:
    """rewards (T, ...) -> the sum of each slot's reward and every later one's."""
    return rewards.flip(0).cumsum(0).flip(0)


def make_episode(
    model: DecisionTransformer,
    own,
    neighbors,
    neighbor_mask,
    neighbor_index,
    actions,
    rewards,
    critic_view: Callable[[torch.Tensor], torch.Tensor],
    explored=None,
) -> Episode:
    """own (T, K, F), neighbors (T, K, N, F_s), neighbor_mask/index (K, N), actions/rewards (T, K);
    ``critic_view`` maps the float64 rewards to what the critics regress on (``critic_rewards``);
    ``explored`` (T, K) marks exploratory actions (in offline data, a perturbed teacher's random ones)."""
    own, neighbors = torch.as_tensor(own), torch.as_tensor(neighbors)
    mask = torch.as_tensor(neighbor_mask).bool()
    rewards = torch.as_tensor(rewards, dtype=torch.float64)
    T, K = rewards.shape
    rtg = returns_to_go(rewards)
    with torch.no_grad():
        x = model.scaler(own, neighbors, mask[None].expand(T, K, -1)).cpu()
        returns = model.scaler.returns(rtg.to(model.scaler.return_scale.device)).cpu()
    return Episode(
        x=x,
        returns=returns,
        actions=torch.as_tensor(actions).long(),
        rewards=critic_view(rewards),
        neighbor_index=torch.as_tensor(neighbor_index).long(),
        neighbor_mask=mask,
        episode_return=float(rtg[0].mean()),
        explored=torch.zeros(T, K, dtype=torch.bool)
        if explored is None
        else torch.as_tensor(explored).bool(),
    )


def scoped_rewards(rewards: torch.Tensor, scope: str) -> torch.Tensor:
    """The per-slot reward (T, K) the critics learn for each agent: its own r_k (own, the paper's),
    or the mean over all agents of r_m (team: sum_m r_m / K, the same for every agent)."""
    if scope == "own":
        return rewards
    return rewards.mean(dim=1, keepdim=True).expand_as(rewards)


def critic_rewards(rewards: torch.Tensor, scale: float, transform: str, scope: str) -> torch.Tensor:
    """What the critics regress on: the ``scope``d reward r over s, or sign(r) log1p(|r| / s) to
    tame the heavy tail of episodes whose queues explode (s: the dataset's mean per-slot |r|)."""
    scaled = scoped_rewards(rewards, scope) / scale
    if transform == "log":
        scaled = torch.sign(scaled) * torch.log1p(scaled.abs())
    return scaled.float()


def episode_arrays(played: EpisodeResult, exploring: list[torch.Tensor] | None, row: int) -> dict:
    """Row ``row`` of a recorded rollout as the arrays of one replay episode (on the CPU)."""
    T, _, K = played.actions.shape
    explored = torch.zeros(T, K, dtype=torch.bool) if exploring is None else torch.stack(exploring)[:, row]
    return {
        "own": played.own[:, row].contiguous(),
        "neighbors": played.neighbors[:, row].contiguous(),
        "neighbor_mask": played.neighbor_mask[row].contiguous(),
        "neighbor_index": played.neighbor_index[row].contiguous(),
        "actions": played.actions[:, row].cpu().contiguous(),
        "rewards": played.rewards[:, row].contiguous(),
        "explored": explored.contiguous(),
    }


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
            raise UserError(f"{Path(run) / 'config.json'} names no dataset and no pretrained run; pass "
                            "--dataset")
        seen.add(str(run))
        run = Path(start)


class FineTuner:
    """Actor, target actor, twin critics and their optimizers; one update of each."""

    def __init__(self, model: DecisionTransformer, config: Config):
        f = config.finetune
        self.f = f
        self.actor = model
        self.target_actor = copy.deepcopy(model).requires_grad_(False).eval()
        # the policy the run started from; not checkpointed, since a resumed run rebuilds it from
        # the same source before loading the tuner's state
        self.reference_actor = copy.deepcopy(model).requires_grad_(False).eval() if f.lambda_kl > 0 else None
        c = model.config
        self.critics = TwinCritics(
            c.x_dim,
            c.max_neighbors,
            c.num_actions,
            f.critic_hidden,
            neighbor_actions=f.neighbor_actions,
            twin=f.twin_critics,
        ).to(next(model.parameters()).device)
        self.actor_optimizer = torch.optim.AdamW(
            model.parameters(), lr=f.actor_learning_rate, weight_decay=config.pretrain.weight_decay
        )
        self.critic_optimizer = torch.optim.Adam(self.critics.online.parameters(), lr=f.critic_learning_rate)

    def recentre_trust_region(self, weights: dict) -> None:
        """With ``kl_reference = selected``, the KL term's reference becomes the policy ``weights``
        (the one validation just selected); otherwise it stays the pretrained policy."""
        if self.f.kl_reference == "selected" and self.reference_actor is not None:
            self.reference_actor.load_state_dict(weights)

    def _to(self, batch: Batch) -> Batch:
        device = next(self.actor.parameters()).device
        return Batch(**{k: v.to(device) for k, v in dataclasses.asdict(batch).items()})

    def critic_step(self, batch: Batch) -> float:
        batch = self._to(batch)
        B, L = batch.actions.shape
        mask = batch.neighbor_mask[:, None].expand(B, L, -1)
        with torch.no_grad():
            probs = torch.softmax(self.target_actor(batch.returns, batch.x, batch.actions, batch.slots), -1)
            next_slot = (batch.slots[:, -1] + batch.has_next.long())[:, None]
            first = torch.softmax(
                self.target_actor(
                    batch.next_returns[:, None], batch.next_x[:, None], batch.actions[:, :1], next_slot
                ),
                -1,
            )
            next_probs = torch.cat([probs[:, 1:], first], dim=1)
            next_x = torch.cat([batch.x[:, 1:], batch.next_x[:, None]], dim=1)
            next_neighbors = torch.cat(
                [batch.neighbor_actions[:, 1:], batch.next_neighbor_actions[:, None]], 1
            )
            has_next = torch.cat(
                [torch.ones(B, L - 1, dtype=torch.bool, device=mask.device), batch.has_next[:, None]], dim=1
            )
            min_q = self.critics.target_minimum(next_x, next_neighbors, mask)
            targets = td_target(batch.rewards, next_probs, min_q, has_next, self.f.critic_gamma)
        q_values = self.critics.values(batch.x, batch.neighbor_actions, mask)
        loss = critic_regression(q_values, batch.actions, targets)
        self.critic_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.critics.online.parameters(), self.f.grad_clip)
        self.critic_optimizer.step()
        polyak_update(self.critics.target, self.critics.online, self.f.polyak)
        return loss.item()

    def actor_step(self, batch: Batch, lambda_rl: float) -> dict:
        batch = self._to(batch)
        self.actor.train()
        logits = self.actor(batch.returns, batch.x, batch.actions, batch.slots)
        q_values = None
        if lambda_rl > 0:
            B, L = batch.actions.shape
            with torch.no_grad():
                mask = batch.neighbor_mask[:, None].expand(B, L, -1)
                q_values = self.critics.values(batch.x, batch.neighbor_actions, mask)[0]
        reference_logits = None
        if self.reference_actor is not None:
            with torch.no_grad():
                reference_logits = self.reference_actor(batch.returns, batch.x, batch.actions, batch.slots)
        imitate = None if self.f.imitate_exploration else ~batch.explored
        loss, info = hybrid_actor_loss(
            logits,
            batch.actions,
            q_values,
            lambda_rl,
            self.f.lambda_entropy,
            imitate,
            reference_logits,
            self.f.lambda_kl,
        )
        self.actor_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.actor.parameters(), self.f.grad_clip)
        self.actor_optimizer.step()
        polyak_update(self.target_actor, self.actor, self.f.polyak)
        return info

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "target_actor": self.target_actor.state_dict(),
            "critics": self.critics.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.target_actor.load_state_dict(state["target_actor"])
        self.critics.load_state_dict(state["critics"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])


def validation_score(returns: list, reference: list, criterion: str) -> float:
    """Higher is better. ``mean``: the mean return, dominated by the heaviest episode (returns are
    negative and scale with the load); ``relative``: the mean over episodes of return / |reference
    return|, the reference being the run's first policy, so that every episode weighs alike."""
    if criterion == "mean":
        return float(np.mean(returns))
    return float(np.mean([r / max(abs(ref), 1e-12) for r, ref in zip(returns, reference, strict=True)]))


def lambda_rl_at(f, iteration: int) -> float:
    """lambda_RL of iteration ``iteration`` (1-based): 0 in the critic warm-up, then a linear ramp."""
    if iteration <= f.critic_warmup_iterations:
        return 0.0
    if f.lambda_rl_ramp_iterations == 0:
        return f.lambda_rl
    return f.lambda_rl * min(1.0, (iteration - f.critic_warmup_iterations) / f.lambda_rl_ramp_iterations)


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


def _moved(config: Config, scenario_name: str, moved: dict) -> Config:
    """``config`` with the network conditions ``moved`` (dotted paths of the scenario's
    ``condition_fields``, e.g. ``power.rings``) set."""
    scenario = SCENARIOS[scenario_name]
    allowed = {f"{scenario.section}.{name}" for name in scenario.condition_fields}
    for path, value in moved.items():
        if path not in allowed:
            raise UserError(f"fine-tuning from a pretrained run can move {', '.join(sorted(allowed))}, "
                            f"not {path}: the others are the pretrained model's")
        config = configuration.override(config, path, value)
    configuration.validate(config)
    return config


def _from_pretrained(config: Config, pretrained: Path, dataset_path: Path | None, moved: dict) -> Source:
    model, state = load_policy(pretrained / "model.pt")
    saved = configuration.from_dict(type(config), json.loads(state["config"]))
    scenario_name = state["scenario"]
    section = SCENARIOS[scenario_name].section
    # the network and the scenario are the pretrained run's, but for the conditions moved;
    # everything else comes from here
    config = dataclasses.replace(
        config, model=saved.model, pretrain=saved.pretrain, **{section: getattr(saved, section)}
    )
    config = _moved(config, scenario_name, moved)
    identity = {
        "pretrained": str(pretrained),
        "pretrained_model_sha256": files.file_sha256(pretrained / "model.pt"),
        "dataset_policy": state["dataset_policy"],
        **({"moved": dict(moved)} if moved else {}),
    }
    dataset = None
    if config.finetune.anchor_episodes > 0:
        if dataset_path is None:
            dataset_path = source_dataset(pretrained)
        if not Path(dataset_path).is_file():
            raise UserError(
                f"anchor episodes need the offline dataset; {dataset_path} does not exist "
                "(pass --dataset, or --set finetune.anchor_episodes=0)"
            )
        dataset = load_dataset(Path(dataset_path), scenario_name)
        identity["dataset_checksum"] = dataset.checksum
    dataset_return = (
        float(dataset.episode_returns.mean())
        if dataset is not None
        else float(state.get("dataset_average_return", np.nan))
    )
    return Source(
        model, scenario_name, config, identity, float(state["target_return"]), dataset, dataset_return
    )


def check_actor_memory(shape: DTConfig, config: Config) -> None:
    """The actor's training (``check_training_memory``): its weights, its target, its trust
    region's reference and the best validated policy kept besides."""
    copies = 3 + (config.finetune.lambda_kl > 0)
    check_training_memory(shape, config.finetune.batch_size, "finetune.batch_size", weight_copies=copies)


def _from_scratch(config: Config, scenario_name: str) -> Source:
    """A randomly initialized DT sized for the scenario, its feature scaler fitted on one
    uniform-random episode (online data: it enters the replay buffer and the interaction budget)."""
    if scenario_name not in SCENARIOS:
        raise UserError(f"unknown scenario {scenario_name!r}; expected one of {', '.join(SCENARIOS)}")
    env = SCENARIOS[scenario_name].make_env(config, "exploration", config.finetune.seed, [0], "cpu")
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


def _anchors(dataset: Dataset, model, count: int, critic_view) -> list[Episode]:
    """The dataset's ``count`` best episodes as played; a perturbed teacher's random actions count
    as exploratory (the critics learn from them, the actor does not imitate them)."""
    order = np.argsort(-dataset.episode_returns.mean(axis=1), kind="stable")[:count]
    return [
        make_episode(
            model,
            dataset.own[n],
            dataset.neighbors[n],
            dataset.neighbor_mask[n],
            dataset.neighbor_index[n],
            dataset.actions[n].astype(np.int64),
            dataset.rewards[n],
            critic_view,
            explored=None if dataset.labels is None else dataset.actions[n] != dataset.labels[n],
        )
        for n in sorted(order.tolist())
    ]


def _resumable(identity: dict) -> dict:
    """What a resumed run must share with the run it continues. The reproduction's dataset list is
    not an input of fine-tuning, and a run may be extended: resumed with more iterations, it
    continues exactly as a run started with that many. The thread count has its own check
    (``checkpoint.refuse_thread_change``); the pretrained run's is part of its weights."""
    kept = json.loads(json.dumps(identity))
    kept.pop("torch_threads", None)
    kept.pop("cpu_capability", None)
    kept["config"].pop("reproduce", None)
    kept["config"]["finetune"].pop("iterations", None)
    kept["config"]["finetune"].pop("threads", None)
    kept["config"].get("pretrain", {}).pop("threads", None)
    return kept


def _open_run(run_dir: Path, source: Source, resume: bool, console: Console,
              allow_thread_change: bool = False) -> dict | None:
    """The checkpoint to resume from (None for a new run), after refusing a start over a run, a
    resume of a different run, one that would shorten it and, but with ``allow_thread_change``, one
    on another thread count; config.json holds the run's identity."""
    checkpoint_path = checkpoint.check_run_folder(run_dir, resume)
    saved_state = None
    identity = {
        "config": configuration.to_dict(source.config),
        "source": source.identity,
        "scenario": source.scenario_name,
        "torch_threads": checkpoint.torch_threads(),
        "cpu_capability": checkpoint.cpu_capability(),
    }
    if resume:
        saved = checkpoint.read_identity(run_dir)
        checkpoint.refuse_changed_resume(run_dir, _resumable(saved), _resumable(identity), "config or source")
        checkpoint.refuse_thread_change(run_dir, saved, allow_thread_change)
        saved_state = checkpoint.load(checkpoint_path)
        done, wanted = saved_state["iteration"], source.config.finetune.iterations
        if wanted < done:
            raise UserError(f"--resume: {run_dir} has run {done} iterations; finetune.iterations = "
                            f"{wanted} cannot shorten it")
        checkpoint.warn_compute_change(run_dir, saved, console)
    write_json(identity, run_dir / "config.json")
    return saved_state


@dataclass
class LoopState:
    """What the online loop carries from one iteration to the next, besides the networks."""

    target_return: float  # the return the actor is conditioned on when it collects
    iteration: int = 0  # iterations done
    selected: dict | None = None  # the policy with the best validation score so far, and its scores
    selected_weights: dict | None = None  # its weights (None: the current policy)
    validation_reference: list | None = None  # per-episode validation returns of the first policy

    def state_dict(self) -> dict:
        return {
            "target_return": self.target_return,
            "iteration": self.iteration,
            "selected": self.selected,
            "selected_weights": self.selected_weights,
            "validation_reference": self.validation_reference,
        }

    def load_state_dict(self, state: dict) -> None:
        self.target_return, self.iteration = state["target_return"], state["iteration"]
        self.selected, self.selected_weights = state["selected"], state["selected_weights"]
        self.validation_reference = state["validation_reference"]


@dataclass
class Collected:
    """What one iteration's rollout tells: every row's return, the evaluation rows' delays."""

    returns: torch.Tensor  # (E, K): row 0 exploratory, then evaluation, then validation rows
    delays: PacketDelays
    explored_fraction: float
    validation: dict = field(default_factory=dict)  # validation_return(s) and score, once validated


class OnlineRun:
    """Actor, critics, replay buffer, sampling RNG and loop state of one fine-tuning run; one
    iteration of the paper's online algorithm; ``state_dict`` is the run's checkpoint."""

    def __init__(self, source: Source, run_dir: Path, device):
        config = source.config
        f = config.finetune
        self.config, self.f, self.source, self.run_dir, self.device = config, f, source, run_dir, device
        self.model = source.model.to(device)
        self.scenario = SCENARIOS[source.scenario_name]
        slots = getattr(config, self.scenario.section).traffic.slots
        self.critic_view = functools.partial(
            critic_rewards,
            scale=float(self.model.scaler.return_scale) / slots,
            transform=f.critic_reward,
            scope=f.critic_reward_scope,
        )
        torch.manual_seed(f.seed)  # critic initialization
        self.tuner = FineTuner(self.model, config)
        self.replay = ReplayBuffer(
            self.model.config.context,
            f.replay_episodes,
            f.anchor_fraction,
            f.return_weighted,
            f.return_temperature,
        )
        if source.dataset is not None:
            for episode in _anchors(source.dataset, self.model, f.anchor_episodes, self.critic_view):
                self.replay.add_anchor(episode)
        self.generator = torch.Generator().manual_seed(stream_seed("exploration", f.seed, 0, "actions"))
        self.state = LoopState(source.initial_target)
        self.evaluation_keys = [
            ("evaluation", config.evaluation.seed, j) for j in range(config.evaluation.episodes)
        ]
        self.validation_keys = [("validation", f.seed, j) for j in range(f.validation_episodes)]
        self.eval_rows = list(range(1, 1 + len(self.evaluation_keys)))

    def validates(self, iteration: int) -> bool:
        """Whether the policy playing ``iteration`` (after ``iteration - 1`` updates) is validated."""
        return bool(self.validation_keys) and (iteration - 1) % self.f.validate_every == 0

    def validation_rows(self, iteration: int) -> list[int]:
        """The rows of the iteration's rollout that are validation episodes (none, off its turn)."""
        first = 1 + len(self.eval_rows)
        return list(range(first, first + len(self.validation_keys))) if self.validates(iteration) else []

    @property
    def replay_dir(self) -> Path:
        return self.run_dir / "replay"

    def state_dict(self) -> dict:
        return {
            "tuner": self.tuner.state_dict(),
            "sampler_rng": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            **self.state.state_dict(),
        }

    def load_state_dict(self, saved: dict) -> None:
        self.tuner.load_state_dict(saved["tuner"])
        self.generator.set_state(saved["sampler_rng"])
        torch.set_rng_state(saved["torch_rng"])
        self.state.load_state_dict(saved)
        if self.state.selected_weights is not None:
            self.tuner.recentre_trust_region(self.state.selected_weights)

    def start(self) -> None:
        """A new run: from scratch, its first (uniform-random) episode is online data."""
        if self.source.first_episode is not None:
            checkpoint.save(self.source.first_episode, self.replay_dir / "episode_0000.pt")
            self.replay.add(
                make_episode(self.model, **self.source.first_episode, critic_view=self.critic_view)
            )

    def restore_replay(self) -> None:
        """A resumed run: the online episodes the buffer held at the checkpoint."""
        done, keep = self.state.iteration, self.f.replay_episodes
        stored = [0] if self.source.first_episode is not None else []
        stored += list(range(max(1, done + 1 - keep), done + 1))
        for index in stored[-keep:]:
            arrays = checkpoint.load(self.replay_dir / f"episode_{index:04d}.pt")
            self.replay.add(make_episode(self.model, **arrays, critic_view=self.critic_view))

    def iteration(self, iteration: int, started: float) -> dict:
        """One iteration of the online algorithm; returns its metrics row."""
        played = self.collect(iteration)
        self.validate_and_select(iteration, played)
        explored_return = float(played.returns[0].double().mean())
        if self.f.running_max_target:
            self.state.target_return = max(self.state.target_return, explored_return)
        critic_losses, actor_infos = self.update(iteration)
        self.state.iteration = iteration
        return self._row(iteration, played, critic_losses, actor_infos, time.perf_counter() - started)

    def collect(self, iteration: int) -> Collected:
        """The exploratory, evaluation and validation episodes in one batched rollout; the
        exploratory episode enters the replay buffer (and replay/, for a resume)."""
        f = self.f
        keys = [("exploration", f.seed, iteration)] + self.evaluation_keys
        keys += self.validation_keys if self.validates(iteration) else []
        env = self.scenario.make_env(self.config, "exploration", f.seed, keys, self.device)
        explore_rng = torch.Generator().manual_seed(stream_seed("exploration", f.seed, iteration, "actions"))

        def exploration():
            return NeighborhoodExploration(
                env.neighbor_index[:1],
                env.neighbor_mask[:1],
                env.num_actions,
                f.exploration_epsilon,
                f.exploration_hold_slots,
                f.exploration_correlated,
                explore_rng,
            )

        actor = DecisionTransformerPolicy.for_config(self.model, self.state.target_return, self.config.model)
        policy = ExploringPolicy(actor, 1, exploration)
        with rollout_threads(self.device):
            played = rollout(env, policy, record_rows=1, keep_rewards=True)
        arrays = episode_arrays(played, policy.exploring, 0)
        if iteration == self.state.iteration + 1:  # the first of this process: before the buffer grows
            self.check_replay_memory(*arrays["actions"].shape)
        checkpoint.save(arrays, self.replay_dir / f"episode_{iteration:04d}.pt")
        self.replay.add(make_episode(self.model, **arrays, critic_view=self.critic_view))
        # summed over the recorded slots, not accumulated during the rollout: the order of the sum
        # is part of what makes a run reproduce exactly
        return Collected(played.rewards.sum(0), played.delays, policy.explored / arrays["actions"].numel())

    def check_replay_memory(self, slots: int, agents: int) -> None:
        """A full replay buffer (online episodes and anchors) must fit in the available memory."""
        f, shape = self.f, self.model.config
        # per slot and agent: X_k and the return (float32), action and neighbors' actions (int64),
        # critic reward (float32), exploration flag
        per_episode = slots * agents * (4 * (shape.x_dim + 2) + 8 * (shape.max_neighbors + 1) + 1)
        episodes = f.replay_episodes + (f.anchor_episodes if self.source.dataset is not None else 0)
        files.check_memory(episodes * per_episode, f"a replay buffer of {episodes} episodes",
                           "lower finetune.replay_episodes (or finetune.anchor_episodes)")

    def validate_and_select(self, iteration: int, played: Collected) -> None:
        """Score the policy that played on the validation rows, if it had them; keep it if it is the
        best so far. It runs before the updates, so the weights kept are those that played."""
        state, f = self.state, self.f
        rows = self.validation_rows(iteration)
        returns = played.returns[rows].double().mean(dim=-1).tolist()
        score = None
        if rows:
            state.validation_reference = state.validation_reference or returns
            score = validation_score(returns, state.validation_reference, f.validation_criterion)
        played.validation = {
            "validation_return": float(np.mean(returns)) if returns else None,
            "validation_returns": returns,
            "validation_score": score,
        }
        better = score is not None and (state.selected is None or score > state.selected["validation_score"])
        if not better:
            return
        evaluation = delay_stats(played.delays.episodes(self.eval_rows))
        eval_return = float(played.returns[self.eval_rows].double().mean())
        state.selected = {
            "policy_iteration": iteration - 1,
            "validation_return": played.validation["validation_return"],
            "validation_score": score,
            "target_return": state.target_return,
            "eval": {"return": eval_return, **evaluation},
        }
        state.selected_weights = {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()}
        self.tuner.recentre_trust_region(self.model.state_dict())

    def update(self, iteration: int) -> tuple[list[float], list[dict]]:
        """``actor_steps`` times: ``critic_steps_per_actor_step`` critic updates, then one actor
        update (none while the critics warm up)."""
        f = self.f
        lambda_rl = lambda_rl_at(f, iteration)
        frozen = iteration <= f.critic_warmup_iterations
        critic_losses, actor_infos = [], []
        for _ in range(f.actor_steps):
            for _ in range(f.critic_steps_per_actor_step):
                critic_losses.append(self.tuner.critic_step(self.replay.sample(f.batch_size, self.generator)))
            if not frozen:
                actor_infos.append(
                    self.tuner.actor_step(self.replay.sample(f.batch_size, self.generator), lambda_rl)
                )
        return critic_losses, actor_infos

    def _row(
        self, iteration: int, played: Collected, critic_losses: list, actor_infos: list, wall: float
    ) -> dict:
        def mean(key):
            return float(np.mean([info[key] for info in actor_infos])) if actor_infos else None

        evaluation = delay_stats(played.delays.episodes(self.eval_rows))
        return {
            "iteration": iteration,
            "policy_iteration": iteration - 1,
            "exploratory_return": float(played.returns[0].double().mean()),
            "eval_return": float(played.returns[self.eval_rows].double().mean()),
            "eval_mean_delay_ms": evaluation["mean_ms"],
            "eval_p90_ms": evaluation["p90_ms"],
            "eval_p99_ms": evaluation["p99_ms"],
            "eval_delivered": evaluation["delivered"],
            **played.validation,
            "critic_loss": float(np.mean(critic_losses)) if critic_losses else None,
            **{key: mean(key) for key in ("ce", "rl_loss", "entropy", "sigma_a", "max_advantage", "kl")},
            "lambda_rl": lambda_rl_at(self.f, iteration),
            "actor_frozen": iteration <= self.f.critic_warmup_iterations,
            "target_return": self.state.target_return,
            "explored_fraction": played.explored_fraction,
            "wall_seconds": wall,
        }

    def checkpoint_if_due(self, iteration: int) -> None:
        """Every ``checkpoint_every`` iterations and at the end: checkpoint.pt, the model.pt kept so
        far, and the replay files no checkpoint needs any more."""
        f = self.f
        if iteration % f.checkpoint_every and iteration != f.iterations:
            return
        checkpoint.save(self.state_dict(), self.run_dir / "checkpoint.pt")
        self.save_kept_so_far()
        if f.snapshots:  # the actor after this iteration, so that selection rules replay afterwards
            snapshot = self.run_dir / "snapshots" / f"iteration_{iteration:04d}" / "model.pt"
            self.save(snapshot, self.state.target_return)
        # a resume restarts from the last checkpoint and reloads the buffer it had, so an online
        # episode is deleted only once that checkpoint no longer needs it
        for stale in self.replay_dir.glob("episode_*.pt"):
            if 1 <= int(stale.stem.removeprefix("episode_")) <= iteration - f.replay_episodes:
                stale.unlink()

    def save(self, path: Path, target_return: float, actor: DecisionTransformer | None = None) -> None:
        save_policy(
            actor or self.model,
            path,
            target_return,
            self.source.scenario_name,
            self.source.identity["dataset_policy"],
            self.config,
            stage=self.source.stage,
            dataset_average_return=self.source.dataset_return,
        )

    def save_kept_so_far(self) -> None:
        """So that a run killed or still going has a policy ``hodt evaluate`` can read; the end of
        the run overwrites it with the final choice."""
        state = self.state
        if self.f.select_on_validation and state.selected_weights is not None:
            kept = copy.deepcopy(self.model)
            kept.load_state_dict(state.selected_weights)
            self.save(self.run_dir / "model.pt", state.selected["target_return"], kept)
        else:
            self.save(self.run_dir / "model.pt", state.target_return)

    def final_scores(self) -> dict:
        """The last policy on the evaluation and validation episodes; it competes in the selection."""
        state, f = self.state, self.f
        final = evaluate_model(
            self.model, self.config, self.source.scenario_name, state.target_return, self.device
        )
        if not self.validation_keys:
            return final
        returns = validation_returns(self.model, self.config, self.source.scenario_name, state.target_return,
                                     self.validation_keys, self.device)
        score = validation_score(returns, state.validation_reference or returns, f.validation_criterion)
        final["validation_return"], final["validation_score"] = float(np.mean(returns)), score
        if state.selected is None or score > state.selected["validation_score"]:
            state.selected = {
                "policy_iteration": f.iterations,
                "validation_return": final["validation_return"],
                "validation_score": score,
                "target_return": state.target_return,
                "eval": final,
            }
            state.selected_weights = None
        return final

    def finish(self, metrics: list[dict], started: float) -> dict:
        """model.pt (the kept policy), last/model.pt, the learning curve and summary.json."""
        f, state = self.f, self.state
        last = self.final_scores()
        final, saved_target = last, state.target_return
        if f.select_on_validation and state.selected_weights is not None:
            self.save(
                self.run_dir / "last" / "model.pt", state.target_return
            )  # `hodt evaluate --run RUN/last`
            self.model.load_state_dict(state.selected_weights)
            final, saved_target = state.selected["eval"], state.selected["target_return"]
        self.save(self.run_dir / "model.pt", saved_target)
        self._learning_curve(metrics, last)
        episodes = configuration.online_episodes(f, from_scratch=self.source.first_episode is not None)
        summary = {
            "scenario": self.source.scenario_name,
            "stage": self.source.stage,
            "dataset_policy": self.source.identity["dataset_policy"],
            "iterations": f.iterations,
            "final": final,
            "last": last,
            "selected": state.selected,
            "model": "selected" if f.select_on_validation else "last",
            "target_return": state.target_return,
            "initial_target_return": self.source.initial_target,
            "dataset_average_return": self.source.dataset_return,
            "interaction_episodes": episodes["total"],
            "online_episodes": episodes,
            "wall_seconds": time.perf_counter() - started,
        }
        write_json(summary, self.run_dir / "summary.json")
        return summary

    def _learning_curve(self, metrics: list[dict], last: dict) -> None:
        # row i was played by the policy after i - 1 iterations; the final policy gets its own point
        curve = [{**row, "iteration": row["policy_iteration"]} for row in metrics]
        curve.append(
            {
                "iteration": self.f.iterations,
                "exploratory_return": float("nan"),
                "eval_return": last["return"],
                "eval_mean_delay_ms": last["mean_ms"],
            }
        )
        selected, source = self.state.selected, self.source
        learning_curve(
            curve,
            self.source.dataset_return,
            self.run_dir / "learning_curve.png",
            title=f"online {source.stage} on {source.scenario_name} / {source.identity['dataset_policy']}",
            x_label="iteration",
            exploratory_key="exploratory_return",
            selected=selected["policy_iteration"] if self.f.select_on_validation and selected else None,
        )


def _earlier_rows(run_dir: Path, before_iteration: int) -> list[dict]:
    """The metrics rows of the iterations a resumed run keeps (later ones are replayed)."""
    lines = (run_dir / "metrics.jsonl").read_text().splitlines() if before_iteration > 1 else []
    return [
        json.loads(line)
        for line in lines
        if line.strip() and json.loads(line)["iteration"] < before_iteration
    ]


def finetune(
    config: Config,
    run_dir: Path,
    device,
    pretrained: Path | None = None,
    scratch_scenario: str | None = None,
    dataset_path: Path | None = None,
    resume: bool = False,
    console: Console | None = None,
    progress: Progress | None = None,
    tensorboard: bool = False,
    moved: dict | None = None,
    allow_thread_change: bool = False,
) -> dict:
    """Fine-tune the policy of ``pretrained`` (a ``hodt pretrain`` run folder), or train from
    scratch on ``scratch_scenario`` when ``pretrained`` is None, with ``finetune.threads`` intra-op
    threads. ``moved``: network conditions (``Scenario.condition_fields``, dotted) the pretrained
    policy is fine-tuned at instead of its own; ``allow_thread_change`` lets a resume on another
    thread count through."""
    with checkpoint.training_threads(config.finetune.threads):
        return _finetune(config, run_dir, device, pretrained, scratch_scenario, dataset_path, resume, console,
                         progress, tensorboard, moved, allow_thread_change)


def _finetune(config: Config, run_dir: Path, device, pretrained: Path | None, scratch_scenario: str | None,
              dataset_path: Path | None, resume: bool, console: Console | None, progress: Progress | None,
              tensorboard: bool, moved: dict | None, allow_thread_change: bool) -> dict:
    console = console or Console(stderr=True)
    run_dir = Path(run_dir)
    if (pretrained is None) == (scratch_scenario is None):
        raise UserError("give either a pretrained run or a scenario to train from scratch")
    source = (
        _from_pretrained(config, Path(pretrained), dataset_path, moved or {})
        if pretrained is not None
        else _from_scratch(config, scratch_scenario)
    )
    check_actor_memory(source.model.config, source.config)
    saved_state = _open_run(run_dir, source, resume, console, allow_thread_change)
    run = OnlineRun(source, run_dir, device)
    if saved_state is not None:
        run.load_state_dict(saved_state)
        run.restore_replay()
    else:
        run.start()
    metrics = _earlier_rows(run_dir, run.state.iteration + 1)
    write_text("".join(json.dumps(row) + "\n" for row in metrics), run_dir / "metrics.jsonl")
    started = time.perf_counter() - (metrics[-1]["wall_seconds"] if metrics else 0.0)
    f = source.config.finetune
    with MetricsLog(run_dir, tensorboard) as log, stage_progress(console, progress) as progress:
        task = progress.add_task(
            "fine-tune", total=f.iterations, completed=run.state.iteration, status="", log="unit"
        )
        for iteration in range(run.state.iteration + 1, f.iterations + 1):
            metrics.append(run.iteration(iteration, started))
            log.append(metrics[-1])
            run.checkpoint_if_due(iteration)
            delay = metrics[-1]["eval_mean_delay_ms"]
            progress.update(
                task, advance=1, status=f"eval delay {delay if delay is not None else float('nan'):.1f} ms"
            )
    return run.finish(metrics, started)
