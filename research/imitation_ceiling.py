"""How close can imitation of a power-allocation teacher get, with local and with global inputs?

The pretrained PA decision transformers stay 22-40% above their WMMSE teachers on the common
evaluation episode. This asks whether the paper's local information structure is the cause. A
plain memoryless classifier (MLP, two hidden layers) is trained by cross-entropy on the teacher's
own episodes, once per input set, and then plays the common evaluation episode greedily:

  local     X_k(t) exactly as the DT sees it (O_k, the neighbors' O_j, their mask), same scaling
  history   local and X_k(t-1)
  neighbors local and the cross gains between k and each neighbor, both directions, relative to
            the direct gains, and the interference of all other transmitters at full power
  global    neighbors and every link's backlog, every gain into and out of k, and k's index

``neighbors`` and ``global`` see the gains the teacher acts on: the current slot's for ideal
WMMSE, the previous slot's for delayed WMMSE. If the ``global`` imitator stays far from its
teacher, the gap is imitation error, not missing information.

Each imitator is scored teacher-forced on 4 further dataset-purpose episodes (accuracy, and on the
queued agent-slots the measures of ``hodt.evaluate.imitation``), then plays the common evaluation
episode greedily, or the episodes ``--eval-seed``/``--eval-episodes`` name (``--eval-seed 100
--eval-episodes 8``: the development episodes), also with hierarchical decoding at each
``--thresholds`` tau. ``--set`` changes the config, e.g. the teacher
(``baselines.wmmse_polish_sweeps=10``).

Run:  uv run python research/imitation_ceiling.py --teacher wmmse [--episodes 16 --steps 6000]
          [--eval-seed 100 --eval-episodes 8 --thresholds 0.5 0.6] [--set FIELD=VALUE ...]
The last line printed is one JSON object with every number of the table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

from hodt.baselines.policy import act
from hodt.config import parse_assignments
from hodt.errors import run_script
from hodt.evaluate.delays import delay_stats
from hodt.evaluate.imitation import imitation_metrics
from hodt.models.decision_transformer import FeatureScaler
from hodt.models.dt_policy import decide as decide_actions
from hodt.scenarios import SCENARIOS, load_config

INPUTS = ("local", "history", "neighbors", "global")
TRAIN_SEED, TEST_SEED = 7, 8  # dataset-purpose seeds; the evaluation episode is disjoint by purpose


def teacher_gain(env, teacher: str) -> torch.Tensor:
    return env.previous_gain if teacher == "delayed_wmmse" else env.gain


def neighbor_features(env, gain: torch.Tensor) -> torch.Tensor:
    """(E, K, 2 N + 1): log10 g_{j->k}/g_kk and g_{k->j}/g_jj per neighbor j, full-power INR."""
    E, K, _ = gain.shape
    index = env.neighbor_index.clamp(min=0)
    direct = torch.diagonal(gain, dim1=1, dim2=2)
    into = torch.gather(gain.transpose(1, 2), 2, index) / direct[..., None]
    out = torch.gather(gain, 2, index) / torch.gather(direct, 1, index.view(E, -1)).view_as(index)
    mask = env.neighbor_mask.double()
    inr = (gain.sum(1) - direct) * float(env.levels[-1]) / env.noise_w
    return torch.cat([torch.log10(into + 1e-30) * mask, torch.log10(out + 1e-30) * mask,
                      torch.log10(inr)[..., None] / 10], dim=-1).float()


def global_features(env, gain: torch.Tensor) -> torch.Tensor:
    """(E, K, 4 K): every backlog, every gain into and out of k (log10, roughly unit scale), k."""
    E, K, _ = gain.shape
    backlog = torch.log10(env.backlog + 1.0)[:, None, :].expand(E, K, K) / 7
    into = torch.log10(gain.transpose(1, 2) / env.noise_w) / 10
    out = torch.log10(gain / env.noise_w) / 10
    return torch.cat([backlog, into, out, torch.eye(K).expand(E, K, K)], dim=-1).float()


def play(config, teacher: str, purpose: str, seed: int, episodes: int, decide=None):
    """One batched episode; the teacher acts unless ``decide(observation, extras)`` is given.
    Returns the environment and, per slot, (observation, extra features, the teacher's action,
    which agents have packets queued)."""
    scenario = SCENARIOS["power"]
    env = scenario.make_env(config, purpose, seed, range(episodes), "cpu")
    teacher_policy = scenario.make_policy(teacher, env, config, seed)
    observation, done, record = env.reset(), False, []
    while not done:
        gain = teacher_gain(env, teacher)
        extras = (neighbor_features(env, gain), global_features(env, gain))
        target = act(teacher_policy, env, observation)
        record.append((observation, extras, target, env.backlog > 0))
        action = target if decide is None else decide(observation, extras)
        step = env.step(action)
        observation, done = step.observation, step.done
    return env, record


class Inputs:
    """The classifier's input for one input set, from observations scaled as the DT scales them."""

    def __init__(self, kind: str, scaler: FeatureScaler):
        self.kind, self.scaler, self.previous = kind, scaler, None

    def __call__(self, observation, extras) -> torch.Tensor:
        x = self.scaler(observation.own, observation.neighbors, observation.neighbor_mask)
        if self.kind == "history":
            previous = torch.zeros_like(x) if self.previous is None else self.previous
            self.previous = x
            return torch.cat([x, previous], dim=-1)
        if self.kind == "neighbors":
            return torch.cat([x, extras[0]], dim=-1)
        if self.kind == "global":
            return torch.cat([x, *extras], dim=-1)
        return x


def tensors(record, inputs: Inputs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    inputs.previous = None
    x = torch.stack([inputs(observation, extras) for observation, extras, *_ in record], dim=1)
    y = torch.stack([target for *_, target, _ in record], dim=1)
    queued = torch.stack([queued for *_, queued in record], dim=1)
    return x.reshape(-1, x.shape[-1]), y.reshape(-1), queued.reshape(-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--teacher", default="wmmse", choices=["wmmse", "delayed_wmmse"])
    parser.add_argument("--episodes", type=int, default=16, help="teacher episodes to learn from")
    parser.add_argument("--steps", type=int, default=6000, help="AdamW steps of batch 512")
    parser.add_argument("--inputs", default=",".join(INPUTS), help="input sets, comma-separated")
    parser.add_argument("--eval-seed", type=int, help="evaluation seed (default: the common episode's)")
    parser.add_argument("--eval-episodes", type=int, default=1, help="evaluation episodes played")
    parser.add_argument("--thresholds", type=float, nargs="*", default=[],
                        help="also play hierarchical decoding at each tau")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="config override")
    args = parser.parse_args()
    kinds = args.inputs.split(",")
    if any(kind not in INPUTS for kind in kinds) or min(args.episodes, args.steps) < 1:
        raise SystemExit(f"--inputs must be among {', '.join(INPUTS)}; --episodes, --steps >= 1")
    torch.manual_seed(0)
    config = load_config("paper", parse_assignments(args.set), scenario="power")
    eval_seed = config.evaluation.seed if args.eval_seed is None else args.eval_seed
    started = time.perf_counter()
    _, train = play(config, args.teacher, "dataset", TRAIN_SEED, args.episodes)
    _, test = play(config, args.teacher, "dataset", TEST_SEED, 4)
    print(f"{args.teacher}: {args.episodes} + 4 episodes played in {time.perf_counter() - started:.0f} s")
    own = torch.stack([observation.own for observation, *_ in train])
    neighbors = torch.stack([observation.neighbors for observation, *_ in train])
    mask = torch.stack([observation.neighbor_mask for observation, *_ in train])
    scaler = FeatureScaler(own.shape[-1], neighbors.shape[-1])
    scaler.fit(own, neighbors[mask], torch.ones(1))
    teacher_env, _ = play(config, args.teacher, "evaluation", eval_seed, args.eval_episodes)
    results = {"teacher": args.teacher, "overrides": args.set, "eval_seed": eval_seed,
               "eval_episodes": args.eval_episodes,
               "teacher_mean_ms": delay_stats(teacher_env.delays())["mean_ms"]}
    decodings = [("greedy", 0.5)] + [("hierarchical", tau) for tau in args.thresholds]

    for kind in kinds:
        x_train, y_train, _ = tensors(train, Inputs(kind, scaler))
        x_test, y_test, queued_test = tensors(test, Inputs(kind, scaler))
        net = nn.Sequential(nn.Linear(x_train.shape[-1], 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(),
                            nn.Linear(256, teacher_env.num_actions))
        optimizer = torch.optim.AdamW(net.parameters(), lr=1e-3)
        schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, 1e-3, total_steps=args.steps)
        for _ in range(args.steps):
            batch = torch.randint(0, x_train.shape[0], (512,))
            loss = F.cross_entropy(net(x_train[batch]), y_train[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            schedule.step()
        with torch.no_grad():
            logits = net(x_test)
            predicted = logits.argmax(-1)
            wrong = predicted != y_test
            silence = wrong & ((predicted == 0) | (y_test == 0))
            row = {"train_ce": F.cross_entropy(net(x_train), y_train).item(),
                   "test_ce": F.cross_entropy(logits, y_test).item(),
                   "test_accuracy": 1.0 - wrong.double().mean().item(),
                   "errors_transmit_vs_silent": (silence.sum() / wrong.sum().clamp(min=1)).item(),
                   "teacher_silent": (y_test == 0).double().mean().item(),
                   "queued": imitation_metrics(predicted, y_test, queued_test)}
            for decoding, tau in decodings:
                live_inputs = Inputs(kind, scaler)

                def decide(observation, extras, net=net, inputs=live_inputs, decoding=decoding, tau=tau):
                    return decide_actions(net(inputs(observation, extras)), decoding, tau)

                env, _ = play(config, args.teacher, "evaluation", eval_seed, args.eval_episodes, decide)
                key = "eval_mean_ms" if decoding == "greedy" else f"eval_mean_ms_tau_{tau}"
                row[key] = delay_stats(env.delays())["mean_ms"]
        results[kind] = row
        silent_share = 100 * row["errors_transmit_vs_silent"]
        queued = row["queued"]
        plays = ", ".join(f"{key.removeprefix('eval_mean_ms').removeprefix('_') or 'greedy'} {ms:.1f}"
                          for key, ms in row.items() if key.startswith("eval_mean_ms"))
        print(f"{kind:9s} train CE {row['train_ce']:.3f}  test CE {row['test_ce']:.3f}  accuracy "
              f"{100 * row['test_accuracy']:.1f}%  (transmit-vs-silent {silent_share:.0f}% of errors); "
              f"queued: accuracy {queued['queued_accuracy']:.1%}, silent/transmit errors "
              f"{queued['silent_when_teacher_transmits']:.1%}/{queued['transmit_when_teacher_silent']:.1%}; "
              f"played: {plays} ms (teacher {results['teacher_mean_ms']:.1f})", flush=True)
    print(json.dumps(results))


if __name__ == "__main__":
    sys.exit(run_script(main))
