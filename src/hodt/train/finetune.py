"""Online fine-tuning of a pretrained decision transformer (paper Sec. II-C, II-D), or online
training from scratch: the paper's online algorithm, ``OnlineRun.iteration`` after iteration.

Start: the actor is the policy of the run's source (``hodt.train.source``); the target actor
copies it, the twin critics and their targets start fresh; the replay buffer holds the anchors
(the offline dataset's best episodes) and the return target is the source's (the dataset's
top-quartile episode return, Sec. II-B). Then, in each iteration:
  1. **collect**: one batched rollout, with the KV-cache path and the current return target, of
     the exploratory episode (fresh channel and traffic, exploration on), the common evaluation
     episode(s) and, every ``validate_every`` iterations, the validation episodes (both greedy);
     the exploratory episode, relabelled with its realized returns-to-go, enters the replay buffer;
  2. **validate and select**: on a validated iteration, the validation score of the policy that
     just played; the best policy so far is kept, before this iteration's updates change it (with
     ``kl_reference = selected`` the KL trust region is recentred on it before those updates);
  3. **return target**: with ``running_max_target``, the running maximum of the exploratory
     episodes' returns (an episode's return is the mean over its agents of R_k(0));
  4. **critic and actor updates**: ``actor_steps`` times, ``critic_steps_per_actor_step`` critic
     updates (TD onto the target critics and the target actor), then one actor update with the
     hybrid loss; each update is followed by a Polyak step of its target network. During the
     critic warm-up the actor is frozen, and lambda_RL then ramps linearly from 0. The
     cross-entropy imitates the actions the policy chose and the anchors' actions, not the
     exploratory ones (``imitate_exploration``); the critics learn from every action;
  5. **log and checkpoint** (the run folder: ``hodt.train.finetune_folder``).

Row i of metrics.jsonl holds the collection of iteration i and the evaluation of the policy that
collected it (after i - 1 iterations of updates). The evaluation episode never enters the replay
buffer, the return target, any update or the model selection.

Model selection: validation episodes have their own seed purpose (disjoint from evaluation and
exploration by construction). With ``select_on_validation``, model.pt is the policy validation
kept among the validated policies (the pretrained one first, then every ``validate_every``
iterations) and the last one: the best score, or with ``selection_rule = paired`` each candidate
against the policy kept so far by a paired test (``hodt.train.selection``).
Each validation episode's value is its mean return, or minus its mean packet delay
(``validation_cost``); ``validation_criterion`` scores their mean, or each relative to the run's
first policy's, averaged. summary.json holds the scores of the kept policy ("final"), of the last
policy ("last"), which was kept ("selected"), and every episode played in the network
("online_episodes": validation episodes count, since they steer the selection).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.progress import Progress

from hodt import checkpoint
from hodt.config import Config
from hodt.data.dataset import Dataset
from hodt.data.replay import Episode, ReplayBuffer
from hodt.envs.seeding import stream_seed
from hodt.envs.traffic import PacketDelays
from hodt.errors import UserError
from hodt.evaluate.delays import delay_stats
from hodt.evaluate.scoring import evaluate_model, validation_returns, validation_values
from hodt.metrics import MetricsLog
from hodt.models.decision_transformer import DecisionTransformer
from hodt.models.dt_policy import DecisionTransformerPolicy, rollout_threads
from hodt.progress import stage_progress
from hodt.rollout import rollout
from hodt.scenarios import SCENARIOS
from hodt.train.episodes import check_replay_memory, critic_rewards, episode_arrays, make_episode
from hodt.train.exploration import ExploringPolicy, NeighborhoodExploration
from hodt.train.finetune_folder import FinetuneFolder, open_finetune_run
from hodt.train.run import kept_metrics, wall_clock_origin
from hodt.train.selection import replaces, validation_score
from hodt.train.source import Source, load_source
from hodt.train.updates import FineTuner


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
    console = console or Console(stderr=True)
    run_dir = Path(run_dir)
    with checkpoint.training_threads(config.finetune.threads):
        source = load_source(config, pretrained, scratch_scenario, dataset_path, moved or {})
        saved_state = open_finetune_run(run_dir, source, resume, console, allow_thread_change)
        run = OnlineRun(source, FinetuneFolder(run_dir, source), device)
        if saved_state is not None:
            run.resume(saved_state)
        else:
            run.start()
        return _iterate(run, console, progress, tensorboard)


def _iterate(run: OnlineRun, console: Console, progress: Progress | None, tensorboard: bool) -> dict:
    """The run's remaining iterations, each logged and checkpointed when due; then its end."""
    metrics = kept_metrics(run.folder.path, "iteration", run.state.iteration + 1)
    started = wall_clock_origin(metrics)
    f = run.f
    with MetricsLog(run.folder.path, tensorboard) as log, stage_progress(console, progress) as progress:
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


class OnlineRun:
    """Actor, critics, replay buffer, sampling RNG and loop state of one fine-tuning run; one
    iteration of the paper's online algorithm; ``state_dict`` is the run's checkpoint."""

    def __init__(self, source: Source, folder: FinetuneFolder, device):
        config = source.config
        f = config.finetune
        self.config, self.f, self.source, self.folder, self.device = config, f, source, folder, device
        self.model = source.model.to(device)
        self.scenario = SCENARIOS[source.scenario_name]
        section = getattr(config, self.scenario.section)
        critic_view = functools.partial(
            critic_rewards,
            scale=float(self.model.scaler.return_scale) / section.traffic.slots,
            transform=f.critic_reward,
            scope=f.critic_reward_scope,
        )
        # arrays of one played episode -> a replay episode
        weight_feature = _weight_feature(f, self.scenario.own_features(section))
        self.episode = functools.partial(make_episode, self.model, critic_view=critic_view,
                                         weight_feature=weight_feature)
        torch.manual_seed(f.seed)  # critic initialization
        self.tuner = FineTuner(self.model, config)
        self.replay = ReplayBuffer(self.model.config.context, f.replay_episodes, f.anchor_fraction,
                                   f.return_weighted, f.return_temperature)
        if source.dataset is not None:
            for episode in _anchors(source.dataset, f.anchor_episodes, self.episode):
                self.replay.add_anchor(episode)
        self.generator = torch.Generator().manual_seed(stream_seed("exploration", f.seed, 0, "actions"))
        self.state = LoopState(source.initial_target)
        evaluation = config.evaluation
        self.evaluation_keys = [("evaluation", evaluation.seed, j) for j in range(evaluation.episodes)]
        self.validation_keys = [("validation", f.seed, j) for j in range(f.validation_episodes)]
        self.eval_rows = list(range(1, 1 + len(self.evaluation_keys)))
        self.replay_checked = False  # the full buffer's memory, checked once a process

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
        if not self.replay_checked:  # the first episode of this process: before the buffer grows
            check_replay_memory(
                f, self.model.config, self.source.dataset is not None, *arrays["actions"].shape
            )
            self.replay_checked = True
        self.folder.save_episode(iteration, arrays)
        self.replay.add(self.episode(**arrays))
        # summed over the recorded slots, not accumulated during the rollout: the order of the sum
        # is part of what makes a run reproduce exactly
        return Collected(played.rewards.sum(0), played.delays, policy.explored / arrays["actions"].numel())

    def validates(self, iteration: int) -> bool:
        """Whether the policy playing ``iteration`` (after ``iteration - 1`` updates) is validated."""
        return bool(self.validation_keys) and (iteration - 1) % self.f.validate_every == 0

    def validation_rows(self, iteration: int) -> list[int]:
        """The rows of the iteration's rollout that are validation episodes (none, off its turn)."""
        first = 1 + len(self.eval_rows)
        return list(range(first, first + len(self.validation_keys))) if self.validates(iteration) else []

    def validate_and_select(self, iteration: int, played: Collected) -> None:
        """Score the policy that played on the validation rows, if it had them; keep it if it is the
        best so far. It runs before the updates, so the weights kept are those that played."""
        state, f = self.state, self.f
        rows = self.validation_rows(iteration)
        returns = (validation_values(played.returns[rows], played.delays.episodes(rows), f.validation_cost)
                   if rows else [])
        score = None
        if rows:
            state.validation_reference = state.validation_reference or returns
            score = validation_score(returns, state.validation_reference, f.validation_criterion)
        played.validation = {
            "validation_return": float(np.mean(returns)) if returns else None,
            "validation_returns": returns,
            "validation_score": score,
        }
        if score is None or not replaces(returns, score, state.selected, f):
            return
        evaluation = delay_stats(played.delays.episodes(self.eval_rows))
        eval_return = float(played.returns[self.eval_rows].double().mean())
        state.selected = {
            "policy_iteration": iteration - 1,
            "validation_return": played.validation["validation_return"],
            "validation_returns": returns,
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

    def finish(self, metrics: list[dict], started: float) -> dict:
        """The last policy competes in the selection; model.pt becomes the kept policy (and
        last/model.pt the last one, when it was not kept); then the learning curve and summary.json."""
        state = self.state
        last = self.final_scores()
        kept, kept_target = self.kept()
        if kept is not self.model:  # for `hodt evaluate --run RUN/last`
            self.folder.save_policy("last/model.pt", self.model, state.target_return)
        self.folder.save_policy("model.pt", kept, kept_target)
        final = last if kept is self.model else state.selected["eval"]
        shown = state.selected if self.f.select_on_validation else None  # on the learning curve
        self.folder.plot_learning_curve(metrics, last, shown["policy_iteration"] if shown else None)
        return self.folder.write_summary(final, last, state.selected, state.target_return, started)

    def final_scores(self) -> dict:
        """The last policy on the evaluation and validation episodes; it competes in the selection."""
        state, f = self.state, self.f
        scenario = self.source.scenario_name
        final = evaluate_model(self.model, self.config, scenario, state.target_return, self.device)
        if not self.validation_keys:
            return final
        returns = validation_returns(
            self.model, self.config, scenario, state.target_return, self.validation_keys, self.device
        )
        score = validation_score(returns, state.validation_reference or returns, f.validation_criterion)
        final["validation_return"], final["validation_score"] = float(np.mean(returns)), score
        final["validation_returns"] = returns
        if replaces(returns, score, state.selected, f):
            state.selected = {
                "policy_iteration": f.iterations,
                "validation_return": final["validation_return"],
                "validation_returns": returns,
                "validation_score": score,
                "target_return": state.target_return,
                "eval": final,
            }
            state.selected_weights = None
        return final

    def kept(self) -> tuple[DecisionTransformer, float]:
        """The policy model.pt holds and its return target: with ``select_on_validation``, the best
        validated one, else (or when that is the current one) the current one."""
        state = self.state
        if self.f.select_on_validation and state.selected_weights is not None:
            kept = copy.deepcopy(self.model)
            kept.load_state_dict(state.selected_weights)
            return kept, state.selected["target_return"]
        return self.model, state.target_return

    def checkpoint_if_due(self, iteration: int) -> None:
        """Every ``checkpoint_every`` iterations and at the end, so that a run killed or still going
        resumes exactly and has a policy ``hodt evaluate`` can read."""
        if iteration % self.f.checkpoint_every == 0 or iteration == self.f.iterations:
            actor = (self.model, self.state.target_return)
            self.folder.save_checkpoint(iteration, self.state_dict(), self.kept(), actor)

    def start(self) -> None:
        """A new run: from scratch, its first (uniform-random) episode is online data."""
        if self.source.first_episode is not None:
            self.folder.save_episode(0, self.source.first_episode)
            self.replay.add(self.episode(**self.source.first_episode))

    def resume(self, saved: dict) -> None:
        """A resumed run: the checkpoint's state and the online episodes its buffer held."""
        self.load_state_dict(saved)
        for arrays in self.folder.buffered_episodes(self.state.iteration):
            self.replay.add(self.episode(**arrays))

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


@dataclass
class LoopState:
    """What the online loop carries from one iteration to the next, besides the networks."""

    target_return: float  # the return the actor is conditioned on when it collects
    iteration: int = 0  # iterations done
    selected: dict | None = None  # the policy with the best validation score so far, and its scores
    selected_weights: dict | None = None  # its weights (None: the current policy)
    validation_reference: list | None = None  # per-episode validation returns of the first policy

    def state_dict(self) -> dict:
        return {entry.name: getattr(self, entry.name) for entry in dataclasses.fields(self)}

    def load_state_dict(self, state: dict) -> None:
        for entry in dataclasses.fields(self):
            setattr(self, entry.name, state[entry.name])


@dataclass
class Collected:
    """What one iteration's rollout tells: every row's return, the evaluation rows' delays."""

    returns: torch.Tensor  # (E, K): row 0 exploratory, then evaluation, then validation rows
    delays: PacketDelays
    explored_fraction: float
    validation: dict = field(default_factory=dict)  # validation_return(s) and score, once validated


def lambda_rl_at(f, iteration: int) -> float:
    """lambda_RL of iteration ``iteration`` (1-based): 0 in the critic warm-up, then a linear ramp."""
    if iteration <= f.critic_warmup_iterations:
        return 0.0
    if f.lambda_rl_ramp_iterations == 0:
        return f.lambda_rl
    return f.lambda_rl * min(1.0, (iteration - f.critic_warmup_iterations) / f.lambda_rl_ramp_iterations)


def _weight_feature(f, own_features) -> int | None:
    """The entry of O_k that weighs each agent-slot in the actor's cross-entropy (``loss_weighting``)."""
    if f.loss_weighting == "uniform":
        return None
    if "backlog_bits" not in own_features:
        raise UserError("finetune.loss_weighting=backlog: this scenario's agents observe no backlog_bits")
    return list(own_features).index("backlog_bits")


def _anchors(dataset: Dataset, count: int, episode) -> list[Episode]:
    """The dataset's ``count`` best episodes as played (``episode``: arrays -> replay episode); a
    perturbed teacher's random actions count as exploratory (the critics learn from them, the actor
    does not imitate them)."""
    order = np.argsort(-dataset.episode_returns.mean(axis=1), kind="stable")[:count]
    return [
        episode(
            own=dataset.own[n],
            neighbors=dataset.neighbors[n],
            neighbor_mask=dataset.neighbor_mask[n],
            neighbor_index=dataset.neighbor_index[n],
            actions=dataset.actions[n].astype(np.int64),
            rewards=dataset.rewards[n],
            explored=None if dataset.labels is None else dataset.actions[n] != dataset.labels[n],
        )
        for n in sorted(order.tolist())
    ]
