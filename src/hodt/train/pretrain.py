"""Offline pretraining of the decision transformer (paper Sec. II-B, Eq. offline loss).

Cross-entropy of the dataset's actions (its teacher's labels where a perturbed teacher played,
``Dataset.targets``) on random windows of L slots drawn from every agent's
trajectory (with ``pretrain.loss_weighting=backlog``, each slot weighted by its agent's backlog);
AdamW with linear warmup and cosine decay, gradient clipping. Each epoch ends with a greedy evaluation on
the common evaluation episode, the target return set to the mean of the dataset's top-quartile
episode returns and decremented by the realized reward, and with the imitation measures of
``hodt.evaluate.imitation`` on the dataset's first ``pretrain.metric_episodes`` episodes:
teacher-forced (the dataset's history in the context, in the context blocks a rollout sees), greedy
as ``model.decoding`` decodes. Those episodes are also trained on: the measures say how well the
model fits its teacher's decisions; the evaluation says how well it plays.

Run folder: config.json (resolved config + dataset identity), metrics.jsonl (one line per
epoch), checkpoint.pt (model, optimizer, scheduler, RNG states; the latest epoch),
model.pt (the final policy), learning_curve.png, summary.json.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.progress import Progress

from hodt import checkpoint
from hodt import config as configuration
from hodt.config import Config
from hodt.data.dataset import Dataset
from hodt.data.dataset import load as load_dataset
from hodt.errors import UserError
from hodt.evaluate.imitation import imitation_metrics
from hodt.evaluate.scoring import evaluate_model
from hodt.metrics import MetricsLog
from hodt.models.decision_transformer import DecisionTransformer, DTConfig
from hodt.models.dt_policy import decide
from hodt.models.io import check_training_memory, dt_config, new_model, save_policy
from hodt.progress import stage_progress
from hodt.scenarios import SCENARIOS
from hodt.train.losses import imitation_loss
from hodt.train.run import (
    computation,
    kept_metrics,
    open_run,
    plot_learning_curve,
    wall_clock_origin,
    write_summary,
)


def _by_agent(array: np.ndarray, device) -> torch.Tensor:
    """(N, T, K) -> (N K, T): one row per agent trajectory, on ``device``."""
    N, T, K = array.shape
    return torch.from_numpy(array).permute(0, 2, 1).reshape(N * K, T).contiguous().to(device)


class WindowSampler:
    """Random windows of L slots from the S = N K agent trajectories of a dataset."""

    def __init__(self, model: DecisionTransformer, dataset: Dataset, device):
        N, T, K = dataset.shape
        scaler = model.scaler
        own = torch.from_numpy(dataset.own)
        neighbors = torch.from_numpy(dataset.neighbors)
        mask = torch.from_numpy(dataset.neighbor_mask)[:, None].expand(N, T, K, -1)
        with torch.no_grad():
            x = scaler(own, neighbors, mask)  # (N, T, K, D)
        self.x = x.permute(0, 2, 1, 3).reshape(N * K, T, -1).contiguous().to(device)
        self.returns = scaler.returns(_by_agent(dataset.returns_to_go, "cpu")).to(device)
        self.actions = _by_agent(dataset.actions.astype(np.int64), device)
        # what the loss imitates; the context holds the actions played
        labelled = dataset.labels is not None
        self.targets = _by_agent(dataset.targets.astype(np.int64), device) if labelled else self.actions
        self.queued = _by_agent(dataset.queued(), device)
        backlog = dataset.backlog()
        self.backlog = None if backlog is None else _by_agent(backlog.astype(np.float32), device)
        self.context = min(model.config.context, T)
        self.sequences, self.slots, self.agents = N * K, T, K
        self.device = device

    def sample(self, batch: int, generator: torch.Generator):
        sequence = torch.randint(self.sequences, (batch,), generator=generator)
        start = torch.randint(self.slots - self.context + 1, (batch,), generator=generator)
        slots = (start[:, None] + torch.arange(self.context)).to(self.device)  # (B, L)
        rows = sequence[:, None].to(self.device)
        backlog = None if self.backlog is None else self.backlog[rows, slots]
        return (self.returns[rows, slots], self.x[rows, slots], self.actions[rows, slots],
                self.targets[rows, slots], slots, backlog)

    def blocks(self, episodes: int):
        """Every slot of every agent of the first ``episodes`` episodes, one context block at a
        time as a rollout sees it (the context restarts every L slots): (returns, x, actions,
        targets, slots, queued), each (episodes K, L) (the last block shorter when L does not divide T)."""
        rows = min(episodes, self.sequences // self.agents) * self.agents
        for start in range(0, self.slots, self.context):
            end = min(start + self.context, self.slots)
            slots = torch.arange(start, end, device=self.device).expand(rows, -1)
            yield (self.returns[:rows, start:end], self.x[:rows, start:end], self.actions[:rows, start:end],
                   self.targets[:rows, start:end], slots, self.queued[:rows, start:end])


@torch.no_grad()
def dataset_imitation(model: DecisionTransformer, sampler: WindowSampler, config: Config) -> dict:
    """``imitation_metrics`` of the model's greedy actions (``model.decoding``) against the dataset's
    on the first ``pretrain.metric_episodes`` episodes, teacher-forced; the model's mode is kept."""
    m, was_training = config.model, model.training
    model.eval()
    predicted, teacher, queued = [], [], []
    for returns, x, actions, targets, slots, block_queued in sampler.blocks(config.pretrain.metric_episodes):
        predicted.append(decide(model(returns, x, actions, slots), m.decoding, m.silence_threshold))
        teacher.append(targets)
        queued.append(block_queued)
    model.train(was_training)
    return imitation_metrics(torch.cat(predicted, 1), torch.cat(teacher, 1), torch.cat(queued, 1))


def model_shape(config: Config, dataset: Dataset) -> DTConfig:
    """The shape of a DT trained on ``dataset``: ``config.model``'s sizes, the data's widths."""
    return dt_config(config.model, dataset.num_actions, dataset.own.shape[-1], dataset.neighbors.shape[-1],
                     dataset.neighbors.shape[-2], dataset.shape[1])


def build_model(config: Config, dataset: Dataset) -> DecisionTransformer:
    """A new DT sized for the dataset, its feature scaler fitted on the dataset's features."""
    N, T, K = dataset.shape
    model = new_model(config, model_shape(config, dataset))
    shared = torch.from_numpy(dataset.neighbors)[torch.from_numpy(dataset.neighbor_mask)[:, None]
                                                 .expand(N, T, K, -1)]
    model.scaler.fit(torch.from_numpy(dataset.own), shared, torch.from_numpy(dataset.episode_returns),
                     torch.from_numpy(dataset.returns_to_go))
    return model


def scenario_config(dataset: Dataset, config: Config) -> Config:
    """The config with the scenario section the dataset was collected under."""
    scenario = SCENARIOS[dataset.scenario]
    section_type = type(getattr(config, scenario.section))
    section = configuration.from_dict(section_type, dataset.scenario_config)
    return dataclasses.replace(config, **{scenario.section: section})


def _schedule(config: Config):
    p = config.pretrain
    total = p.epochs * p.steps_per_epoch

    def factor(step: int) -> float:
        if step < p.warmup_steps:
            return (step + 1) / p.warmup_steps
        progress = (step - p.warmup_steps) / max(1, total - p.warmup_steps)
        return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    return factor


def _identity(config: Config, dataset_path: Path, dataset: Dataset) -> dict:
    return {"config": configuration.to_dict(config), "dataset": str(dataset_path),
            "dataset_policy": dataset.policy, "dataset_action_noise": dataset.action_noise,
            "dataset_scenario": dataset.scenario, "dataset_shape": list(dataset.shape),
            "dataset_checksum": dataset.checksum, **computation()}


def _resumable_part(identity: dict, scenario_name: str) -> dict:
    """What a resumed run must share with the run it continues: the dataset and the config sections
    pretraining reads (a later stage's settings may change); the thread count has its own check
    (``checkpoint.refuse_thread_change``)."""
    sections = (SCENARIOS[scenario_name].section, "model", "pretrain", "evaluation")
    config = json.loads(json.dumps({name: identity["config"].get(name) for name in sections}))
    (config["pretrain"] or {}).pop("threads", None)
    return {"dataset_shape": identity.get("dataset_shape"),
            "dataset_checksum": identity.get("dataset_checksum"), "config": config}


class Pretrainer:
    """The model, its AdamW optimizer, the warmup-cosine schedule and the window-sampling RNG."""

    def __init__(self, model: DecisionTransformer, config: Config):
        p = config.pretrain
        self.p = p
        self.model = model
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=p.learning_rate,
                                           weight_decay=p.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, _schedule(config))
        self.generator = torch.Generator().manual_seed(p.seed)
        torch.manual_seed(p.seed)

    def step(self, sampler: WindowSampler) -> float:
        """One cross-entropy step (Eq. offline loss) on a batch of windows."""
        batch = sampler.sample(self.p.batch_size, self.generator)
        returns, x, actions, targets, slots, backlog = batch
        logits = self.model(returns, x, actions, slots)
        loss = imitation_loss(logits, targets, backlog if self.p.loss_weighting == "backlog" else None)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.p.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        return loss.item()

    def state_dict(self, epoch: int) -> dict:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "sampler_rng": self.generator.get_state(),
                "torch_rng": torch.get_rng_state(), "epoch": epoch}

    def load_state_dict(self, state: dict) -> int:
        """Restores a checkpoint; returns the epoch it ended."""
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.generator.set_state(state["sampler_rng"])
        torch.set_rng_state(state["torch_rng"])
        return state["epoch"]


def _epoch_row(epoch: int, p, losses: list[float], learning_rate: float, evaluation: dict,
               imitation: dict, wall: float) -> dict:
    return {"epoch": epoch, "step": epoch * p.steps_per_epoch, "loss": float(np.mean(losses)),
            "learning_rate": learning_rate, "eval_return": evaluation["return"],
            "eval_mean_delay_ms": evaluation["mean_ms"], "eval_p90_ms": evaluation["p90_ms"],
            "eval_p99_ms": evaluation["p99_ms"], "eval_delivered": evaluation["delivered"],
            **{f"imitation_{key}": value for key, value in imitation.items()}, "wall_seconds": wall}


def _epoch_status(evaluation: dict, imitation: dict) -> str:
    """The epoch bar's status: the evaluation's delay, and on queued dataset slots the accuracy,
    the two transmit/silent errors (DT silent / DT transmits) and the level errors' distance."""
    status = f"delay {evaluation['mean_ms'] or float('nan'):.1f} ms"
    if imitation.get("queued_accuracy") is None:
        return status
    distance = imitation["level_error_distance"]
    distance = float("nan") if distance is None else distance
    silent, transmit = imitation["silent_when_teacher_transmits"], imitation["transmit_when_teacher_silent"]
    return (f"{status}, queued acc {imitation['queued_accuracy']:.1%}, silent/transmit errors "
            f"{silent:.1%}/{transmit:.1%}, level distance {distance:.2f}")


def pretrain(config: Config, dataset_path: Path, run_dir: Path, device, resume: bool = False,
             console: Console | None = None, progress: Progress | None = None,
             tensorboard: bool = False, allow_thread_change: bool = False) -> dict:
    """Pretrain a DT on ``dataset_path`` in ``run_dir`` (or continue it there with ``resume``), with
    ``pretrain.threads`` intra-op threads; ``allow_thread_change`` lets a resume on another count through."""
    with checkpoint.training_threads(config.pretrain.threads):
        return _pretrain(config, dataset_path, run_dir, device, resume, console, progress, tensorboard,
                         allow_thread_change)


def _pretrain(config: Config, dataset_path: Path, run_dir: Path, device, resume: bool,
              console: Console | None, progress: Progress | None, tensorboard: bool,
              allow_thread_change: bool) -> dict:
    console = console or Console(stderr=True)
    dataset = load_dataset(dataset_path)
    config = scenario_config(dataset, config)
    if config.pretrain.loss_weighting == "backlog" and dataset.backlog() is None:
        raise UserError(f"pretrain.loss_weighting=backlog: dataset {dataset_path} records no backlog_bits")
    check_training_memory(model_shape(config, dataset), config.pretrain.batch_size, "pretrain.batch_size",
                          weight_copies=1)
    run_dir = Path(run_dir)
    saved = open_run(run_dir, _identity(config, dataset_path, dataset), resume, console,
                     resumable=lambda identity: _resumable_part(identity, dataset.scenario),
                     differs="config or dataset", counter="epoch", allow_thread_change=allow_thread_change)
    model = build_model(config, dataset).to(device)
    trainer = Pretrainer(model, config)
    first_epoch = trainer.load_state_dict(saved) + 1 if saved is not None else 1
    metrics = kept_metrics(run_dir, "epoch", first_epoch)
    target_return = dataset.top_quartile_return()
    sampler = WindowSampler(model, dataset, device)
    p = config.pretrain
    started = wall_clock_origin(metrics)
    with MetricsLog(run_dir, tensorboard) as log, stage_progress(console, progress) as progress:
        epochs = progress.add_task("epochs", total=p.epochs, completed=first_epoch - 1, status="", log="unit")
        steps = progress.add_task("steps ", total=p.steps_per_epoch, status="")
        for epoch in range(first_epoch, p.epochs + 1):
            model.train()
            progress.reset(steps)
            losses = []
            for _ in range(p.steps_per_epoch):
                losses.append(trainer.step(sampler))
                progress.update(steps, advance=1, status=f"loss {losses[-1]:.4f}")
            evaluation = evaluate_model(trainer.model, config, dataset.scenario, target_return, device)
            imitation = dataset_imitation(trainer.model, sampler, config) if p.metric_episodes else {}
            metrics.append(_epoch_row(epoch, p, losses, trainer.scheduler.get_last_lr()[0], evaluation,
                                      imitation, time.perf_counter() - started))
            log.append(metrics[-1])
            checkpoint.save(trainer.state_dict(epoch), run_dir / "checkpoint.pt")
            progress.update(epochs, advance=1, status=_epoch_status(evaluation, imitation))
    return _finish(trainer.model, run_dir, config, dataset, target_return, metrics)


def _finish(model: DecisionTransformer, run_dir: Path, config: Config, dataset: Dataset,
            target_return: float, metrics: list[dict]) -> dict:
    """model.pt, the learning curve and summary.json of a finished run."""
    dataset_return = float(dataset.episode_returns.mean())
    save_policy(model, run_dir / "model.pt", target_return, dataset.scenario, dataset.policy, config,
                dataset_average_return=dataset_return)
    plot_learning_curve(run_dir, metrics, dataset_return, f"offline pretraining on {dataset.scenario} / "
                        f"{dataset.policy}", "epoch")
    summary = {"scenario": dataset.scenario, "dataset_policy": dataset.policy,
               "epochs": config.pretrain.epochs, "final": metrics[-1], "target_return": target_return,
               "dataset_average_return": dataset_return,
               "wall_seconds": metrics[-1]["wall_seconds"]}
    write_summary(run_dir, summary)
    return summary
