"""Does fine-tuning's supervised part alone lose a good start, and through what: the cross-entropy's
weighting or the size of the optimizer's first steps?

From a pretrained start (``--start RUN``: its ``model.pt``), ``--steps`` actor updates of the
supervised part of fine-tuning's loss (cross-entropy, entropy bonus and KL to the start, with power's
fine-tuning values at the paper preset, no RL term) on windows of the start's own dataset
(``--dataset``, the pretraining sampler's windows, ``finetune.batch_size`` of them), with a fresh
AdamW as fine-tuning starts one. Arms: the cross-entropy unweighted (fine-tuning's) or weighted by
each agent-slot's backlog (what the start learned with), at each ``--lr``. After each step of
``--score-at`` the policy plays ``--episodes`` development episodes of ``--seed``; each score is the
geometric-mean change of its per-episode mean delay against the start's (every packet counted).

Run:  uv run python research/first_update_probe.py \\
          --start docs/experiments/improvement-operator/starts/best-medium-s0 \\
          --dataset OUT/stages/collect-medium-KEY/dataset.h5 [--lr 1e-4,1e-5] [--score-at 1,5,20]
The last line printed is one JSON object with every number.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from pathlib import Path

import torch

from hodt import config as configuration
from hodt.data.dataset import load as load_dataset
from hodt.envs.seeding import check_not_sealed
from hodt.errors import run_script
from hodt.evaluate.scoring import score_run
from hodt.models.io import load_policy, save_policy
from hodt.report.claims import paired_interval, percent
from hodt.scenarios import load_config
from hodt.train.losses import hybrid_actor_loss, imitation_loss
from hodt.train.pretrain import WindowSampler


def supervised_loss(logits, targets, weights, reference_logits, f) -> torch.Tensor:
    """Fine-tuning's loss without the RL term, its cross-entropy optionally weighted."""
    if weights is None:
        return hybrid_actor_loss(logits, targets, None, 0.0, f.lambda_entropy,
                                 reference_logits=reference_logits, lambda_kl=f.lambda_kl)[0]
    log_probs = torch.log_softmax(logits, -1)
    entropy = -(log_probs.exp() * log_probs).sum(-1).mean()
    reference = torch.log_softmax(reference_logits, -1)
    kl = (reference.exp() * (reference - log_probs)).sum(-1).mean()
    return imitation_loss(logits, targets, weights) - f.lambda_entropy * entropy + f.lambda_kl * kl


def probe(start: Path, dataset_path: Path, weighted: bool, lr: float, score_at: list[int], seed: int,
          episodes: int, start_episodes: list[float]) -> list[dict]:
    model, state = load_policy(start / "model.pt")
    trained = configuration.from_dict(configuration.Config, json.loads(state["config"]))
    f = load_config("paper", {}, "power").finetune  # the values fine-tuning runs with
    reference = copy.deepcopy(model).requires_grad_(False).eval()
    sampler = WindowSampler(model, load_dataset(dataset_path), "cpu")
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=trained.pretrain.weight_decay)
    generator = torch.Generator().manual_seed(f.seed)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for step in range(1, max(score_at) + 1):
            returns, x, actions, targets, slots, backlog = sampler.sample(f.batch_size, generator)
            model.train()
            logits = model(returns, x, actions, slots)
            with torch.no_grad():
                reference_logits = reference(returns, x, actions, slots)
            loss = supervised_loss(logits, targets, backlog if weighted else None, reference_logits, f)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), f.grad_clip)
            optimizer.step()
            if step in score_at:
                path = Path(folder) / "model.pt"
                save_policy(model.eval(), path, state["target_return"], state["scenario"],
                            state["dataset_policy"], trained)
                scored = score_run(path, trained, seed, episodes, "cpu")
                change = paired_interval(scored["episodes"], start_episodes)
                rows.append({"step": step, "mean_ms": scored["mean_ms"], "geometric": change["geometric"],
                             "ci95": change["ci95"], "loss": loss.item()})
                arm = "weighted" if weighted else "unweighted"
                print(f"{arm} lr {lr:g} step {step}: {scored['mean_ms']:.1f} ms, "
                      f"{percent(change['geometric'])} against the start", flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--start", type=Path, required=True, help="a pretraining run folder (model.pt)")
    parser.add_argument("--dataset", type=Path, required=True, help="the start's own dataset")
    parser.add_argument("--lr", default="1e-4,1e-5", help="actor learning rates, comma-separated")
    parser.add_argument("--score-at", default="1,5,20", help="steps after which the policy plays")
    parser.add_argument("--seed", type=int, default=100, help="development evaluation seed")
    parser.add_argument("--episodes", type=int, default=8)
    args = parser.parse_args()
    check_not_sealed("evaluation", args.seed)
    score_at = sorted({int(s) for s in args.score_at.split(",")})
    _, state = load_policy(args.start / "model.pt")
    trained = configuration.from_dict(configuration.Config, json.loads(state["config"]))
    start_scores = score_run(args.start / "model.pt", trained, args.seed, args.episodes, "cpu")
    print(f"start: {start_scores['mean_ms']:.1f} ms on {args.episodes} development episodes", flush=True)
    arms = {}
    for lr in (float(v) for v in args.lr.split(",")):
        for weighted in (False, True):
            name = f"{'weighted' if weighted else 'unweighted'} lr={lr:g}"
            arms[name] = probe(args.start, args.dataset, weighted, lr, score_at, args.seed, args.episodes,
                               start_scores["episodes"])
    print(json.dumps({"start": str(args.start), "dataset": str(args.dataset), "seed": args.seed,
                      "episodes": args.episodes, "start_ms": start_scores["mean_ms"], "arms": arms}))


if __name__ == "__main__":
    sys.exit(run_script(main))
