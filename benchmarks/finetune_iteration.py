"""Where a paper-preset fine-tuning iteration spends its time, and how close it runs to the
machine's matmul rate.

The shipped pretrained medium DT (``docs/results/reproduce-power-paper/policies/dt_pretrained_medium``)
is fine-tuned on its own dataset (collected again: 40 delayed-WMMSE episodes, checksum equal to the
one the policy records) for ``--iterations`` steady-state iterations of the paper preset: one
exploratory and one evaluation episode of 1000 slots in one batched rollout, then 20 x (2 critic +
1 actor) updates on batches of 32 blocks. The critic warm-up and the lambda_RL ramp are off, so every
timed iteration has its actor updates; the first iteration (it validates) and the second (it counts
the FLOPs) are not timed.

Each part is timed where it is called (wall clock, one thread, as every reproduction runs):
rollout = DT decisions (``DecisionTransformerPolicy.act``) + simulator steps (``PowerEnv.step``) +
the rest (exploration, recording, building the episodes' simulator, adding the episode to the
replay buffer); updates = critic steps + actor steps, each including its replay sampling. FLOPs
are counted on one call per part (a decision in the middle of a context) with
``torch.utils.flop_counter.FlopCounterMode``; the floor of a part is its FLOPs at the single-thread
float32 matmul rate measured in the same run on the part's own shapes (a 38 x 128 by 128 x 512
product for the rollout's decisions, 1920 x 128 by 128 x 512 for the updates).

Run:  uv run python benchmarks/finetune_iteration.py [--iterations 3]
The last line printed is one JSON object {name, value, unit, reference, ratio}: the median
iteration time, the FLOP floor of an iteration measured in the same run, and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from hodt.data.dataset import collect, save
from hodt.envs.power import PowerEnv
from hodt.models.dt_policy import DecisionTransformerPolicy
from hodt.scenarios import SCENARIOS, load_config
from hodt.train.finetune import OnlineRun
from hodt.train.finetune_folder import FinetuneFolder
from hodt.train.source import load_source
from hodt.train.updates import FineTuner

REPOSITORY = Path(__file__).resolve().parents[1]
START = REPOSITORY / "docs/results/reproduce-power-paper/policies/dt_pretrained_medium"
STEADY = {"finetune.critic_warmup_iterations": 0, "finetune.lambda_rl_ramp_iterations": 0}
COUNTED_CALL = 5  # past a context's first slot, which has no previous action to feed


def matmul_gflops(rows: int, inner: int = 128, cols: int = 512, repeats: int = 200) -> float:
    """Single-thread float32 rate of a (rows x inner) by (inner x cols) product, median of 5."""
    a, b = torch.randn(rows, inner), torch.randn(inner, cols)
    rates = []
    for _ in range(5):
        started = time.perf_counter()
        for _ in range(repeats):
            torch.mm(a, b)
        rates.append(2 * rows * inner * cols * repeats / (time.perf_counter() - started) / 1e9)
    return statistics.median(rates)


class Parts:
    """Wall time and, for one call of each part (the ``COUNTED_CALL``-th), FLOPs, by wrapping the
    callables."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.flops: dict[str, int] = {}
        self.counting = False

    def wrap(self, owner, attribute: str, part: str) -> None:
        original = getattr(owner, attribute)

        def timed(*args, **kwargs):
            self.calls[part] += 1
            if self.calls[part] == COUNTED_CALL and not self.counting:
                self.counting = True
                counter = FlopCounterMode(display=False)
                try:
                    with counter:
                        result = original(*args, **kwargs)
                finally:
                    self.counting = False
                self.flops[part] = counter.get_total_flops()
                return result
            started = time.perf_counter()
            result = original(*args, **kwargs)
            self.seconds[part] += time.perf_counter() - started
            return result

        setattr(owner, attribute, timed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=3, help="timed iterations (median reported)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, 1 thread, cpu {torch.backends.cpu.get_cpu_capability()}, "
          f"1-minute load average {load:.2f}")
    config = load_config("paper", STEADY, "power")
    parts = Parts()
    parts.wrap(DecisionTransformerPolicy, "act", "decisions")
    parts.wrap(PowerEnv, "step", "simulator")
    parts.wrap(FineTuner, "critic_step", "critic")
    parts.wrap(FineTuner, "actor_step", "actor")
    with tempfile.TemporaryDirectory() as scratch:
        dataset = Path(scratch) / "medium.h5"
        save(collect(config, SCENARIOS["power"], "delayed_wmmse", 40, 0, "cpu"), dataset)
        source = load_source(config, START, None, dataset, {})
        run = OnlineRun(source, FinetuneFolder(Path(scratch) / "run", source), "cpu")
        run.start()
        started = time.perf_counter()
        run.iteration(1, started)  # validates: more episodes than a steady-state iteration
        parts.calls.clear()
        run.iteration(2, started)  # each part's FLOPs are counted here, on one call
        parts.seconds.clear()
        parts.calls.clear()
        walls, rollouts = [], []
        for iteration in range(3, 3 + args.iterations):
            before = time.perf_counter()
            collect_before = dict(parts.seconds)
            run.iteration(iteration, started)
            walls.append(time.perf_counter() - before)
            rollouts.append(walls[-1] - sum(parts.seconds[p] - collect_before.get(p, 0.0)
                                            for p in ("critic", "actor")))
    n = args.iterations
    per = {part: parts.seconds[part] / n for part in ("decisions", "simulator", "critic", "actor")}
    rollout = statistics.median(rollouts)
    per["rest"] = rollout - per["decisions"] - per["simulator"]
    small, large = matmul_gflops(38), matmul_gflops(1920)
    slots = config.power.traffic.slots
    flops = {"decisions": parts.flops["decisions"] * slots, "critic": parts.flops["critic"] * 40,
             "actor": parts.flops["actor"] * 20}
    floors = {"decisions": flops["decisions"] / small / 1e9, "critic": flops["critic"] / large / 1e9,
              "actor": flops["actor"] / large / 1e9}
    wall = statistics.median(walls)
    print(f"matmul rate, one thread: {small:.1f} GFLOP/s (38 rows), {large:.1f} GFLOP/s (1920 rows)")
    print(f"iteration: {wall:.2f} s (median of {n}); per part, mean per iteration:")
    print("| part | seconds | share | GFLOP | floor (s) | time / floor |")
    print("|---|---:|---:|---:|---:|---:|")
    for part, seconds in per.items():
        gflop = flops.get(part)
        floor = floors.get(part)
        known = floor is not None
        print(f"| {part} | {seconds:.2f} | {seconds / wall:.0%} | {f'{gflop / 1e9:.0f}' if known else '—'} | "
              f"{f'{floor:.2f}' if known else '—'} | {f'{seconds / floor:.1f}x' if known else '—'} |")
    floor = sum(floors.values())
    print(json.dumps({"name": "finetune_iteration_s", "value": round(wall, 3), "unit": "s",
                      "reference": round(floor, 3), "ratio": round(wall / floor, 3)}))


if __name__ == "__main__":
    main()
