"""Online fine-tuning of a pretrained decision transformer (paper Sec. II-C, II-D), or online
training from scratch.

One iteration:
  1. one vectorized rollout of the exploratory episode (fresh channel/traffic, exploration on) and
     the common evaluation episode (greedy), both with the KV-cache path and the current return
     target;
  2. the exploratory episode, relabelled with its realized returns-to-go, enters the replay buffer;
  3. ``actor_steps`` times: ``critic_steps_per_actor_step`` critic updates (TD onto the target
     critics and the target actor), then one actor update with the hybrid loss; every update is
     followed by a Polyak step of its target network. During the critic warm-up the actor is
     frozen, and lambda_RL then ramps linearly from 0. The cross-entropy imitates the actions the
     policy chose and the anchors' actions, not the exploratory ones (``imitate_exploration``);
     the critics learn from every action.

Row i of metrics.jsonl holds the collection of iteration i and the evaluation of the policy that
collected it (after i - 1 iterations of updates). The evaluation episode never enters the replay
buffer, the return target, any update or the model selection.

Model selection: the same rollout plays ``validation_episodes`` greedy episodes of their own seed
purpose (disjoint from evaluation and exploration by construction). With
``select_on_validation``, model.pt is the policy with the best validation score over every policy
the run played (the pretrained one first) and the last one. ``validation_criterion`` scores the
mean return, or the per-episode return relative to the run's first policy, averaged. summary.json
holds the scores of the kept policy ("final"), of the last policy ("last") and which was kept
("selected"). With ``kl_reference = selected`` the KL trust region (``lambda_kl``) is centred on the
policy validation selected last instead of the pretrained one; a resumed run rebuilds that centre
from the checkpoint's selected weights.

The return target starts at the pretrained policy's (the dataset's top-quartile episode return,
Sec. II-B) and, with ``running_max_target``, becomes the running maximum of the exploratory
episodes' returns; an episode's return is the mean over its agents of R_k(0) throughout.

Run folder: config.json, metrics.jsonl, checkpoint.pt (networks, target networks, optimizers,
target, RNG; every ``checkpoint_every`` iterations and at the end), replay/ (the online episodes of
the buffer, one file per iteration), model.pt (the kept actor, loadable by ``hodt evaluate``;
rewritten at every checkpoint with the policy kept so far, so that an unfinished run has one),
last/model.pt (the last actor, when validation kept an earlier one), learning_curve.png,
summary.json.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.progress import Progress

from hodt import config as configuration
from hodt.baselines.policy import LocalPolicy, UniformRandom
from hodt.config import Config
from hodt.data.dataset import Dataset
from hodt.data.dataset import load as load_dataset
from hodt.data.replay import Batch, Episode, ReplayBuffer
from hodt.envs.seeding import stream_seed
from hodt.envs.traffic import PacketDelays
from hodt.errors import UserError
from hodt.evaluate.rollout import delay_stats, rollout
from hodt.files import write_json
from hodt.models.critic import TwinCritics, polyak_update
from hodt.models.decision_transformer import DecisionTransformer, DTConfig
from hodt.models.dt_policy import DecisionTransformerPolicy, rollout_threads
from hodt.progress import stage_progress
from hodt.scenarios import SCENARIOS
from hodt.train import checkpoint
from hodt.train.exploration import NeighborhoodExploration
from hodt.train.losses import critic_regression, hybrid_actor_loss, td_target
from hodt.train.pretrain import evaluate_model, load_policy, save_policy


class ExploringPolicy(LocalPolicy):
    """The actor on every row; the first ``explore_rows`` rows get the exploration process on top.
    The transformer's history records the played action."""

    def __init__(self, actor: DecisionTransformerPolicy, explore_rows: int, make_exploration):
        self.actor = actor
        self.explore_rows = explore_rows
        self.make_exploration = make_exploration  # (observation-free) called after reset
        self.exploration: NeighborhoodExploration | None = None
        self.explored = 0
        self.last_exploring: torch.Tensor | None = None  # (E, K) who played an exploratory action

    def act(self, observation):
        actions = self.actor.act(observation)
        if observation.slot == 0:
            self.exploration = self.make_exploration()
        self.last_exploring = torch.zeros(actions.shape, dtype=torch.bool, device=actions.device)
        if self.exploration is not None and self.explore_rows:
            rows = slice(0, self.explore_rows)
            explored, exploring = self.exploration(actions[rows])
            actions = torch.cat([explored, actions[self.explore_rows :]])
            self.last_exploring[rows] = exploring
            self.explored += int(exploring.sum())
            self.actor.played(actions)
        return actions

    def record(self, reward):
        self.actor.record(reward)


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
    ``explored`` (T, K) marks exploratory actions (none in offline data)."""
    own, neighbors = torch.as_tensor(own), torch.as_tensor(neighbors)
    mask = torch.as_tensor(neighbor_mask).bool()
    rewards = torch.as_tensor(rewards, dtype=torch.float64)
    T, K = rewards.shape
    rtg = rewards.flip(0).cumsum(0).flip(0)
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


def _episode_arrays(record: dict, row: int) -> dict:
    return {
        "own": record["own"][:, row].contiguous(),
        "neighbors": record["neighbors"][:, row].contiguous(),
        "neighbor_mask": record["neighbor_mask"][row].contiguous(),
        "neighbor_index": record["neighbor_index"][row].contiguous(),
        "actions": record["actions"][:, row].contiguous(),
        "rewards": record["rewards"][:, row].contiguous(),
        "explored": record["explored"][:, row].contiguous(),
    }


def run_episodes(env, policy, record_rows: int) -> dict:
    """One batched episode; records the first ``record_rows`` rows' observations, actions, rewards."""
    observation = env.reset()
    own, neighbors, actions, rewards, explored = [], [], [], [], []
    done = False
    while not done:
        action = policy.act(observation)
        exploring = getattr(policy, "last_exploring", None)
        explored.append(torch.zeros(action.shape, dtype=torch.bool) if exploring is None else exploring.cpu())
        own.append(observation.own[:record_rows].float().cpu())
        neighbors.append(observation.neighbors[:record_rows].float().cpu())
        step = env.step(action)
        policy.record(step.reward)
        actions.append(action.cpu())
        rewards.append(step.reward.cpu())
        observation, done = step.observation, step.done
    rewards_t = torch.stack(rewards)  # (T, E, K)
    return {
        "own": torch.stack(own),
        "neighbors": torch.stack(neighbors),
        "neighbor_mask": env.neighbor_mask.cpu(),
        "neighbor_index": env.neighbor_index.cpu(),
        "explored": torch.stack(explored),
        "actions": torch.stack(actions),
        "rewards": rewards_t,
        "returns": rewards_t.sum(0),
        "delays": env.delays(),
    }


def _select(delays: PacketDelays, rows: list[int]) -> PacketDelays:
    keep = torch.isin(delays.episode, torch.tensor(rows, device=delays.episode.device))
    return PacketDelays(
        delays.delay_s[keep],
        delays.episode[keep],
        delays.link[keep],
        delays.arrival_slot[keep],
        delays.undelivered[rows],
    )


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
            logits, batch.actions, q_values, lambda_rl, self.f.lambda_entropy, imitate,
            reference_logits, self.f.lambda_kl,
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


def _validation_returns(model, config: Config, scenario_name: str, target: float, keys, device) -> list:
    """Per-agent mean return of the greedy policy on each validation episode."""
    env = SCENARIOS[scenario_name].make_env(config, "validation", config.finetune.seed, keys, device)
    was_training = model.training
    with rollout_threads(device):
        result = rollout(env, DecisionTransformerPolicy(model, target))
    model.train(was_training)
    return result.returns.double().mean(dim=-1).tolist()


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


def _file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _model_from_env(config: Config, scenario_name: str) -> tuple[DecisionTransformer, dict]:
    """A randomly initialized DT sized for the scenario, and a uniform-random episode to fit its
    feature scaler on (online data: it enters the replay buffer and the interaction budget)."""
    scenario = SCENARIOS[scenario_name]
    env = scenario.make_env(config, "exploration", config.finetune.seed, [0], "cpu")
    record = run_episodes(env, _Recorded(UniformRandom(env, config.finetune.seed)), 1)
    m = config.model
    T, _, K, F = record["own"].shape
    dt_config = DTConfig(
        num_actions=env.num_actions,
        own_features=F,
        shared_features=record["neighbors"].shape[-1],
        max_neighbors=record["neighbors"].shape[-2],
        context=m.context,
        max_slots=T,
        d_model=m.d_model,
        n_layer=m.n_layer,
        n_head=m.n_head,
        dropout=m.dropout,
    )
    torch.manual_seed(config.pretrain.seed)
    model = DecisionTransformer(dt_config)
    arrays = _episode_arrays(record, 0)
    mask = arrays["neighbor_mask"][None].expand(T, K, -1)
    rtg0 = arrays["rewards"].sum(0)
    model.scaler.fit(arrays["own"], arrays["neighbors"][mask], rtg0[None])
    return model, arrays


class _Recorded(LocalPolicy):
    """A local policy with the ``record`` hook the episode runner calls."""

    def __init__(self, policy):
        self.policy = policy

    def act(self, observation):
        return self.policy.act(observation)

    def record(self, reward):
        pass


def _anchors(dataset: Dataset, model, count: int, critic_view) -> list[Episode]:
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
        )
        for n in sorted(order.tolist())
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
) -> dict:
    """Fine-tune the policy of ``pretrained`` (a ``hodt pretrain`` run folder), or train from
    scratch on ``scratch_scenario`` when ``pretrained`` is None."""
    console = console or Console(stderr=True)
    run_dir = Path(run_dir)
    f = config.finetune
    if (pretrained is None) == (scratch_scenario is None):
        raise UserError("give either a pretrained run or a scenario to train from scratch")
    dataset = None
    if pretrained is not None:
        model, state = load_policy(Path(pretrained) / "model.pt")
        saved = configuration.from_dict(type(config), json.loads(state["config"]))
        scenario_name = state["scenario"]
        section = SCENARIOS[scenario_name].section
        # the network and the scenario are the pretrained run's; everything else comes from here
        config = dataclasses.replace(
            config, model=saved.model, pretrain=saved.pretrain, **{section: getattr(saved, section)}
        )
        source = {
            "pretrained": str(pretrained),
            "pretrained_model_sha256": _file_digest(Path(pretrained) / "model.pt"),
            "dataset_policy": state["dataset_policy"],
        }
        initial_target = float(state["target_return"])
        if f.anchor_episodes > 0:
            if dataset_path is None:
                identity = json.loads((Path(pretrained) / "config.json").read_text())
                dataset_path = Path(identity["dataset"])
            if not Path(dataset_path).is_file():
                raise UserError(
                    f"anchor episodes need the offline dataset; {dataset_path} does not exist "
                    "(pass --dataset, or --set finetune.anchor_episodes=0)"
                )
            dataset = load_dataset(Path(dataset_path), scenario_name)
            source["dataset_checksum"] = dataset.checksum
        dataset_return = float(state.get("dataset_average_return", np.nan))
    else:
        scenario_name = scratch_scenario
        if scenario_name not in SCENARIOS:
            raise UserError(f"unknown scenario {scenario_name!r}; expected one of {', '.join(SCENARIOS)}")
        model, first_episode = _model_from_env(config, scenario_name)
        source = {"scratch": scenario_name, "dataset_policy": "scratch"}
        initial_target = float(first_episode["rewards"].sum(0).double().mean())
        dataset_return = None
    if dataset is not None:
        dataset_return = float(dataset.episode_returns.mean())
    scenario = SCENARIOS[scenario_name]
    model = model.to(device)
    slots = getattr(config, scenario.section).traffic.slots
    reward_scale = float(model.scaler.return_scale) / slots
    critic_view = functools.partial(critic_rewards, scale=reward_scale, transform=f.critic_reward,
                                    scope=f.critic_reward_scope)
    identity = {"config": configuration.to_dict(config), "source": source, "scenario": scenario_name}

    checkpoint_path = checkpoint.check_run_folder(run_dir, resume)
    if resume:
        saved_identity = json.loads((run_dir / "config.json").read_text())
        current = json.loads(json.dumps(identity))
        # The reproduction's dataset list is not an input of fine-tuning, and a run may be extended:
        # resumed with more iterations, it continues exactly as a run started with that many.
        for entry in (saved_identity, current):
            entry["config"].pop("reproduce", None)
            entry["config"]["finetune"].pop("iterations", None)
        if saved_identity != current:
            raise UserError(f"--resume: {run_dir} was started with a different config or source")
        saved_state = checkpoint.load(checkpoint_path)
        done = saved_state["iteration"]
        if f.iterations < done:
            raise UserError(f"--resume: {run_dir} has run {done} iterations; finetune.iterations = "
                            f"{f.iterations} cannot shorten it")
        write_json(identity, run_dir / "config.json")
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(identity, run_dir / "config.json")

    torch.manual_seed(f.seed)  # critic initialization
    tuner = FineTuner(model, config)
    replay = ReplayBuffer(
        model.config.context, f.replay_episodes, f.anchor_fraction, f.return_weighted, f.return_temperature
    )
    if dataset is not None:
        for episode in _anchors(dataset, model, f.anchor_episodes, critic_view):
            replay.add_anchor(episode)
    replay_dir = run_dir / "replay"
    generator = torch.Generator().manual_seed(stream_seed("exploration", f.seed, 0, "actions"))
    target = initial_target
    metrics: list[dict] = []
    first_iteration = 1
    # the policy with the best validation score so far: which one, its scores, its weights
    selected: dict | None = None
    selected_weights: dict | None = None
    validation_reference: list | None = None  # per-episode validation returns of the first policy
    if resume:
        tuner.load_state_dict(saved_state["tuner"])
        generator.set_state(saved_state["sampler_rng"])
        torch.set_rng_state(saved_state["torch_rng"])
        target = saved_state["target_return"]
        first_iteration = saved_state["iteration"] + 1
        selected, selected_weights = saved_state["selected"], saved_state["selected_weights"]
        validation_reference = saved_state.get("validation_reference")  # absent before session 5
        if selected_weights is not None:
            tuner.recentre_trust_region(selected_weights)
        metrics = [
            json.loads(line)
            for line in (run_dir / "metrics.jsonl").read_text().splitlines()
            if line.strip() and json.loads(line)["iteration"] < first_iteration
        ]
        stored = [0] if scratch_scenario else []
        stored += list(range(max(1, first_iteration - f.replay_episodes), first_iteration))
        for index in stored[-f.replay_episodes :]:
            replay.add(
                make_episode(
                    model,
                    **checkpoint.load(replay_dir / f"episode_{index:04d}.pt"),
                    critic_view=critic_view,
                )
            )
    else:
        if scratch_scenario:
            checkpoint.save(first_episode, replay_dir / "episode_0000.pt")
            replay.add(
                make_episode(model, **first_episode, critic_view=critic_view)
            )
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metrics))

    stage = "finetuned" if pretrained is not None else "scratch"
    policy_name = source["dataset_policy"]

    def save(path: Path, target_return: float, actor: DecisionTransformer = model) -> None:
        save_policy(actor, path, target_return, scenario_name, policy_name, config, stage=stage,
                    dataset_average_return=dataset_return)

    def save_kept_so_far() -> None:
        # so that a run killed or still going has a policy `hodt evaluate` can read; the end of the
        # run overwrites it with the final choice
        if f.select_on_validation and selected_weights is not None:
            kept = copy.deepcopy(model)
            kept.load_state_dict(selected_weights)
            save(run_dir / "model.pt", selected["target_return"], kept)
        else:
            save(run_dir / "model.pt", target)

    started = time.perf_counter() - (metrics[-1]["wall_seconds"] if metrics else 0.0)
    eval_rows = list(range(1, 1 + config.evaluation.episodes))
    validation_keys = [("validation", f.seed, j) for j in range(f.validation_episodes)]
    validation_rows = list(range(1 + len(eval_rows), 1 + len(eval_rows) + len(validation_keys)))
    with stage_progress(console, progress) as progress:
        task = progress.add_task("fine-tune", total=f.iterations, completed=first_iteration - 1, status="")
        for iteration in range(first_iteration, f.iterations + 1):
            keys = [("exploration", f.seed, iteration)] + [
                ("evaluation", config.evaluation.seed, j) for j in range(config.evaluation.episodes)
            ] + validation_keys
            env = scenario.make_env(config, "exploration", f.seed, keys, device)
            explore_rng = torch.Generator().manual_seed(
                stream_seed("exploration", f.seed, iteration, "actions")
            )

            def exploration(env=env, explore_rng=explore_rng):
                return NeighborhoodExploration(
                    env.neighbor_index[:1],
                    env.neighbor_mask[:1],
                    env.num_actions,
                    f.exploration_epsilon,
                    f.exploration_hold_slots,
                    f.exploration_correlated,
                    explore_rng,
                )

            policy = ExploringPolicy(DecisionTransformerPolicy(model, target), 1, exploration)
            with rollout_threads(device):
                record = run_episodes(env, policy, 1)
            arrays = _episode_arrays(record, 0)
            checkpoint.save(arrays, replay_dir / f"episode_{iteration:04d}.pt")
            episode = make_episode(model, **arrays, critic_view=critic_view)
            replay.add(episode)
            explored_return = record["returns"][0].double()
            evaluation = delay_stats(_select(record["delays"], eval_rows))
            eval_return = float(record["returns"][eval_rows].double().mean())
            validation_returns = record["returns"][validation_rows].double().mean(dim=-1).tolist()
            validation_return = float(np.mean(validation_returns)) if validation_rows else None
            score = None
            if validation_rows:
                validation_reference = validation_reference or validation_returns
                score = validation_score(validation_returns, validation_reference, f.validation_criterion)
            if score is not None and (selected is None or score > selected["validation_score"]):
                # the updates of this iteration come below: the weights are still those that played
                selected = {"policy_iteration": iteration - 1, "validation_return": validation_return,
                            "validation_score": score, "target_return": target,
                            "eval": {"return": eval_return, **evaluation}}
                selected_weights = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
                tuner.recentre_trust_region(model.state_dict())
            if f.running_max_target:
                target = max(target, float(explored_return.mean()))

            lambda_rl = lambda_rl_at(f, iteration)
            frozen = iteration <= f.critic_warmup_iterations
            critic_losses, actor_infos = [], []
            for _ in range(f.actor_steps):
                for _ in range(f.critic_steps_per_actor_step):
                    critic_losses.append(tuner.critic_step(replay.sample(f.batch_size, generator)))
                if not frozen:
                    actor_infos.append(tuner.actor_step(replay.sample(f.batch_size, generator), lambda_rl))

            def mean(key, infos=actor_infos):
                return float(np.mean([info[key] for info in infos])) if infos else None

            row = {
                "iteration": iteration,
                "policy_iteration": iteration - 1,
                "exploratory_return": float(explored_return.mean()),
                "eval_return": eval_return,
                "eval_mean_delay_ms": evaluation["mean_ms"],
                "eval_p90_ms": evaluation["p90_ms"],
                "eval_p99_ms": evaluation["p99_ms"],
                "eval_delivered": evaluation["delivered"],
                "validation_return": validation_return,
                "validation_returns": validation_returns,
                "validation_score": score,
                "critic_loss": float(np.mean(critic_losses)) if critic_losses else None,
                "ce": mean("ce"),
                "rl_loss": mean("rl_loss"),
                "entropy": mean("entropy"),
                "sigma_a": mean("sigma_a"),
                "max_advantage": mean("max_advantage"),
                "kl": mean("kl"),
                "lambda_rl": lambda_rl,
                "actor_frozen": frozen,
                "target_return": target,
                "explored_fraction": policy.explored / record["actions"][:, 0].numel(),
                "wall_seconds": time.perf_counter() - started,
            }
            metrics.append(row)
            with (run_dir / "metrics.jsonl").open("a") as handle:
                handle.write(json.dumps(row) + "\n")
            if iteration % f.checkpoint_every == 0 or iteration == f.iterations:
                checkpoint.save(
                    {
                        "tuner": tuner.state_dict(),
                        "sampler_rng": generator.get_state(),
                        "torch_rng": torch.get_rng_state(),
                        "target_return": target,
                        "iteration": iteration,
                        "selected": selected,
                        "selected_weights": selected_weights,
                        "validation_reference": validation_reference,
                    },
                    checkpoint_path,
                )
                save_kept_so_far()
                # a resume restarts from the last checkpoint and reloads the buffer it had, so an
                # online episode is deleted only once that checkpoint no longer needs it (deleting
                # it as it left the buffer broke resuming a run killed between two checkpoints)
                for stale in replay_dir.glob("episode_*.pt"):
                    if 1 <= int(stale.stem.removeprefix("episode_")) <= iteration - f.replay_episodes:
                        stale.unlink()
            delay = evaluation["mean_ms"]
            progress.update(
                task, advance=1, status=f"eval delay {delay if delay is not None else float('nan'):.1f} ms"
            )

    final = evaluate_model(model, config, scenario_name, target, device)
    if validation_keys:
        returns = _validation_returns(model, config, scenario_name, target, validation_keys, device)
        final_score = validation_score(returns, validation_reference or returns, f.validation_criterion)
        final["validation_return"] = float(np.mean(returns))
        final["validation_score"] = final_score
        if selected is None or final_score > selected["validation_score"]:
            selected = {"policy_iteration": f.iterations, "validation_return": final["validation_return"],
                        "validation_score": final_score, "target_return": target, "eval": final}
            selected_weights = None
    last, saved_target = final, target

    if f.select_on_validation and selected_weights is not None:
        save(run_dir / "last" / "model.pt", target)  # so that `hodt evaluate --run RUN/last` scores it
        model.load_state_dict(selected_weights)
        final, saved_target = selected["eval"], selected["target_return"]
    save(run_dir / "model.pt", saved_target)
    from hodt.report.figures import learning_curve

    # row i was played by the policy after i - 1 iterations; the final policy gets its own point
    curve = [{**row, "iteration": row["policy_iteration"]} for row in metrics]
    curve.append(
        {
            "iteration": f.iterations,
            "exploratory_return": float("nan"),
            "eval_return": last["return"],
            "eval_mean_delay_ms": last["mean_ms"],
        }
    )
    learning_curve(
        curve,
        dataset_return,
        run_dir / "learning_curve.png",
        title=f"online {stage} on {scenario_name} / {policy_name}",
        x_label="iteration",
        exploratory_key="exploratory_return",
        selected=selected["policy_iteration"] if f.select_on_validation and selected else None,
    )
    summary = {
        "scenario": scenario_name,
        "stage": stage,
        "dataset_policy": policy_name,
        "iterations": f.iterations,
        "final": final,
        "last": last,
        "selected": selected,
        "model": "selected" if f.select_on_validation else "last",
        "target_return": target,
        "initial_target_return": initial_target,
        "dataset_average_return": dataset_return,
        "interaction_episodes": f.iterations + (1 if scratch_scenario else 0),
        "wall_seconds": time.perf_counter() - started,
    }
    write_json(summary, run_dir / "summary.json")
    return summary
