"""How representative is one evaluation episode? Per-episode mean delays across many drops.

    uv run python research/evaluation_episode_scan.py [--episodes 64] [--wmmse-episodes 16]

Prints the distribution of the full-power mean delay over the episodes of evaluation seed 0, the
population means of all five baselines over the first few episodes, and episode 0 of seeds 0..11:
the numbers behind docs/evaluation-episode.md and the default evaluation seed.
"""

from __future__ import annotations

import argparse
import statistics
import sys

from hodt.baselines.power import POWER_METHODS, make_power_policy
from hodt.config import load
from hodt.envs.power import PowerEnv
from hodt.errors import run_script
from hodt.rollout import rollout


def per_episode_mean_ms(config, method: str, seed: int, episodes: int) -> list[float]:
    env = PowerEnv(config.power, "evaluation", seed, range(episodes))
    delays = rollout(env, make_power_policy(method, env, config.baselines, seed)).delays
    return [float(delays.delay_s[delays.episode == e].mean() * 1e3) for e in range(episodes)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--wmmse-episodes", type=int, default=16)
    parser.add_argument("--seeds", type=int, default=12)
    args = parser.parse_args()
    config = load()
    full = per_episode_mean_ms(config, "full_power", 0, args.episodes)
    print(f"full power, seed 0, {args.episodes} episodes: median {statistics.median(full):.1f} ms, "
          f"mean {statistics.mean(full):.1f} ms, min {min(full):.1f}, max {max(full):.1f}")
    print("sorted:", " ".join(f"{v:.0f}" for v in sorted(full)))
    print(f"\nper-episode mean delay averaged over episodes 0..{args.wmmse_episodes - 1} of seed 0:")
    print("| method | mean over episodes (ms) | min | max |\n| --- | --- | --- | --- |")
    for method in POWER_METHODS:
        values = per_episode_mean_ms(config, method, 0, args.wmmse_episodes)
        print(f"| {method} | {statistics.mean(values):.1f} | {min(values):.1f} | {max(values):.1f} |")
    print("\nepisode 0 of each evaluation seed, full power:")
    for seed in range(args.seeds):
        print(f"seed {seed}: {per_episode_mean_ms(config, 'full_power', seed, 1)[0]:.1f} ms")


if __name__ == "__main__":
    sys.exit(run_script(main))
