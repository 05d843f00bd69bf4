"""Offline pretraining of the decision transformer (paper Sec. II-B, Eq. offline loss).

Cross-entropy of the dataset's actions on random windows of L slots drawn from every agent's
trajectory; AdamW with linear warmup and cosine decay, gradient clipping. Each epoch ends with a
greedy evaluation on the common evaluation episode, the target return set to the mean of the
dataset's top-quartile episode returns and decremented by the realized reward.

Run folder: config.json (resolved config + dataset identity), metrics.jsonl (one line per
epoch), checkpoint.pt (model, optimizer, scheduler, RNG states; the latest epoch), model.pt (the
final policy), learning_curve.png, summary.json.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from rich.console import Console
from rich.progress import Progress

from hodt import config as configuration
from hodt.config import Config
from hodt.data.dataset import Dataset
from hodt.data.dataset import load as load_dataset
from hodt.errors import UserError
from hodt.evaluate.rollout import delay_stats, rollout
from hodt.files import write_json
from hodt.models.decision_transformer import DecisionTransformer, DTConfig
from hodt.models.dt_policy import DecisionTransformerPolicy, rollout_threads
from hodt.progress import stage_progress
from hodt.scenarios import SCENARIOS
from hodt.train import checkpoint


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
        rtg = torch.from_numpy(dataset.returns_to_go).permute(0, 2, 1).reshape(N * K, T)
        self.returns = scaler.returns(rtg).to(device)
        self.actions = torch.from_numpy(dataset.actions.astype(np.int64)).permute(0, 2, 1).reshape(N * K, T)
        self.actions = self.actions.contiguous().to(device)
        self.context = min(model.config.context, T)
        self.sequences, self.slots = N * K, T
        self.device = device

    def sample(self, batch: int, generator: torch.Generator):
        sequence = torch.randint(self.sequences, (batch,), generator=generator)
        start = torch.randint(self.slots - self.context + 1, (batch,), generator=generator)
        slots = (start[:, None] + torch.arange(self.context)).to(self.device)  # (B, L)
        rows = sequence[:, None].to(self.device)
        return self.returns[rows, slots], self.x[rows, slots], self.actions[rows, slots], slots


def build_model(config: Config, dataset: Dataset) -> DecisionTransformer:
    N, T, K = dataset.shape
    m = config.model
    dt_config = DTConfig(
        num_actions=dataset.num_actions, own_features=dataset.own.shape[-1],
        shared_features=dataset.neighbors.shape[-1], max_neighbors=dataset.neighbors.shape[-2],
        context=m.context, max_slots=T, d_model=m.d_model, n_layer=m.n_layer, n_head=m.n_head,
        dropout=m.dropout,
    )
    torch.manual_seed(config.pretrain.seed)
    model = DecisionTransformer(dt_config)
    shared = torch.from_numpy(dataset.neighbors)[torch.from_numpy(dataset.neighbor_mask)[:, None]
                                                 .expand(N, T, K, -1)]
    model.scaler.fit(torch.from_numpy(dataset.own), shared, torch.from_numpy(dataset.episode_returns))
    return model


def scenario_config(dataset: Dataset, config: Config) -> Config:
    """The config with the scenario section the dataset was collected under."""
    scenario = SCENARIOS[dataset.scenario]
    section_type = type(getattr(config, scenario.section))
    section = configuration.from_dict(section_type, dataset.scenario_config)
    return dataclasses.replace(config, **{scenario.section: section})


def evaluate_model(model: DecisionTransformer, config: Config, scenario_name: str, target_return: float,
                   device, use_cache: bool = True) -> dict:
    """Greedy rollout on the common evaluation episode(s): mean per-agent return and delays."""
    scenario = SCENARIOS[scenario_name]
    env = scenario.make_env(config, "evaluation", config.evaluation.seed,
                            range(config.evaluation.episodes), device)
    was_training = model.training
    with rollout_threads(device):
        result = rollout(env, DecisionTransformerPolicy(model, target_return, use_cache=use_cache))
    model.train(was_training)
    return {"return": float(result.returns.mean()), **delay_stats(result.delays)}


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
            "dataset_policy": dataset.policy, "dataset_scenario": dataset.scenario,
            "dataset_shape": list(dataset.shape), "dataset_checksum": dataset.checksum}


def pretrain(config: Config, dataset_path: Path, run_dir: Path, device, resume: bool = False,
             console: Console | None = None, progress: Progress | None = None) -> dict:
    console = console or Console(stderr=True)
    dataset = load_dataset(dataset_path)
    config = scenario_config(dataset, config)
    run_dir = Path(run_dir)
    identity = _identity(config, dataset_path, dataset)
    checkpoint_path = checkpoint.check_run_folder(run_dir, resume)
    if resume:
        saved = json.loads((run_dir / "config.json").read_text())
        same = all(saved.get(key) == identity[key] for key in ("dataset_shape", "dataset_checksum"))
        # only the sections pretraining reads must match: a later stage's settings may change
        sections = (SCENARIOS[dataset.scenario].section, "model", "pretrain", "evaluation")
        same = same and all(saved["config"].get(name) == identity["config"][name] for name in sections)
        if not same:
            raise UserError(f"--resume: {run_dir} was started with a different config or dataset")

    model = build_model(config, dataset).to(device)
    p = config.pretrain
    optimizer = torch.optim.AdamW(model.parameters(), lr=p.learning_rate, weight_decay=p.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _schedule(config))
    generator = torch.Generator().manual_seed(p.seed)
    torch.manual_seed(p.seed)
    target_return = dataset.top_quartile_return()
    dataset_return = float(dataset.episode_returns.mean())
    metrics: list[dict] = []
    first_epoch = 1
    if resume:
        state = checkpoint.load(checkpoint_path)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        generator.set_state(state["sampler_rng"])
        torch.set_rng_state(state["torch_rng"])
        first_epoch = state["epoch"] + 1
        metrics = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()
                   if line.strip() and json.loads(line)["epoch"] < first_epoch]
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(identity, run_dir / "config.json")
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metrics))

    sampler = WindowSampler(model, dataset, device)
    started = time.perf_counter() - (metrics[-1]["wall_seconds"] if metrics else 0.0)
    with stage_progress(console, progress) as progress:
        epochs = progress.add_task("epochs", total=p.epochs, completed=first_epoch - 1, status="")
        steps = progress.add_task("steps ", total=p.steps_per_epoch, status="")
        for epoch in range(first_epoch, p.epochs + 1):
            model.train()
            progress.reset(steps)
            losses = []
            for _ in range(p.steps_per_epoch):
                returns, x, actions, slots = sampler.sample(p.batch_size, generator)
                logits = model(returns, x, actions, slots)
                loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), actions.reshape(-1))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), p.grad_clip)
                optimizer.step()
                scheduler.step()
                losses.append(loss.item())
                progress.update(steps, advance=1, status=f"loss {loss.item():.4f}")
            evaluation = evaluate_model(model, config, dataset.scenario, target_return, device)
            row = {"epoch": epoch, "step": epoch * p.steps_per_epoch, "loss": float(np.mean(losses)),
                   "learning_rate": scheduler.get_last_lr()[0], "eval_return": evaluation["return"],
                   "eval_mean_delay_ms": evaluation["mean_ms"], "eval_p90_ms": evaluation["p90_ms"],
                   "eval_p99_ms": evaluation["p99_ms"], "eval_delivered": evaluation["delivered"],
                   "wall_seconds": time.perf_counter() - started}
            metrics.append(row)
            with (run_dir / "metrics.jsonl").open("a") as f:
                f.write(json.dumps(row) + "\n")
            checkpoint.save({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                             "scheduler": scheduler.state_dict(), "sampler_rng": generator.get_state(),
                             "torch_rng": torch.get_rng_state(), "epoch": epoch}, checkpoint_path)
            progress.update(epochs, advance=1, status=f"delay {evaluation['mean_ms'] or float('nan'):.1f} ms")

    save_policy(model, run_dir / "model.pt", target_return, dataset.scenario, dataset.policy, config,
                dataset_average_return=dataset_return)
    from hodt.report.figures import learning_curve

    learning_curve(metrics, dataset_return, run_dir / "learning_curve.png",
                   title=f"offline pretraining on {dataset.scenario} / {dataset.policy}", x_label="epoch")
    summary = {"scenario": dataset.scenario, "dataset_policy": dataset.policy, "epochs": p.epochs,
               "final": metrics[-1], "target_return": target_return, "dataset_average_return": dataset_return,
               "wall_seconds": metrics[-1]["wall_seconds"]}
    write_json(summary, run_dir / "summary.json")
    return summary


def save_policy(model: DecisionTransformer, path: Path, target_return: float, scenario: str,
                dataset_policy: str, config: Config, stage: str = "pretrained",
                dataset_average_return: float | None = None) -> None:
    """The actor alone, with what ``hodt evaluate`` needs: target return, scenario, config."""
    checkpoint.save({"model_config": dataclasses.asdict(model.config), "state_dict": model.state_dict(),
                     "target_return": target_return, "scenario": scenario, "dataset_policy": dataset_policy,
                     "stage": stage, "dataset_average_return": dataset_average_return,
                     "config": json.dumps(configuration.to_dict(config))}, path)


def load_policy(path: Path) -> tuple[DecisionTransformer, dict]:
    state = checkpoint.load(path)
    model = DecisionTransformer(DTConfig(**state["model_config"]))
    model.load_state_dict(state["state_dict"])
    return model.eval(), state
