"""Coverage of a sweep's 95% claim interval when every training seed plays the same test episodes.

Simulated per-episode log-ratios y[s, e] = mu + u_s + b_e + eps[s, e] for S seeds × E episodes:
u_s ~ N(0, seed_sd) a training seed's effect, b_e an episode's effect shared by every seed and
eps[s, e] ~ N(0, noise_sd) the seed-by-episode rest. b_e is heavy-tailed as in the real test sets,
where a few episodes carry most of a gap: a typical episode is N(typical, episode_sd) and an
episode is heavy with probability heavy_share, adding an exponential amount of mean heavy_mean
(sign included). The estimand is the known mean mu = typical + heavy_share * heavy_mean.

For each design and replication: whether each interval around the mean log-ratio covers mu,
(a) the Student-t interval over the seeds' means (each seed's mean over episodes), (b) the percentile
bootstrap over seeds only, (c) the two-stage bootstrap that resamples seeds and, shared by the
seeds, episodes (``hodt.report.claims.log_ratio_interval``, what ``hodt sweep`` reports) and, for
reference, (d) the bootstrap over episodes only (every seed kept). Coverage is the share of
replications covered (its Monte Carlo standard error beside it); width is the mean width in log-ratio.

Run:  uv run python research/sweep_interval_coverage.py
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np
from scipy import stats

from hodt.errors import run_script
from hodt.report.claims import log_ratio_interval

METHODS = ("t_over_seeds", "bootstrap_seeds", "two_stage", "bootstrap_episodes")


def design(text: str) -> tuple[int, int]:
    seeds, _, episodes = text.partition("x")
    try:
        pair = int(seeds), int(episodes)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a design is SEEDSxEPISODES, e.g. 5x48, not {text!r}") from None
    if pair[0] < 2 or pair[1] < 2:
        raise argparse.ArgumentTypeError(f"a design needs at least 2 seeds and 2 episodes, not {text!r}")
    return pair


def simulate(rng: np.random.Generator, seeds: int, episodes: int, args) -> np.ndarray:
    heavy = rng.random(episodes) < args.heavy_share
    episode = (args.typical + args.episode_sd * rng.standard_normal(episodes)
               + heavy * np.sign(args.heavy_mean) * rng.exponential(abs(args.heavy_mean), episodes))
    seed = args.seed_sd * rng.standard_normal(seeds)
    noise = args.noise_sd * rng.standard_normal((seeds, episodes))
    return seed[:, None] + episode[None, :] + noise


def _percentile(means: np.ndarray) -> tuple[float, float]:
    low, high = np.quantile(means, [0.025, 0.975])
    return float(low), float(high)


def intervals(y: np.ndarray, resamples: int, seed: int) -> dict[str, tuple[float, float]]:
    seeds, episodes = y.shape
    rng = np.random.default_rng(seed)
    per_seed = y.mean(axis=1)
    half = stats.t.ppf(0.975, seeds - 1) * per_seed.std(ddof=1) / math.sqrt(seeds)
    seed_counts = rng.multinomial(seeds, np.full(seeds, 1 / seeds), size=resamples)
    episode_counts = rng.multinomial(episodes, np.full(episodes, 1 / episodes), size=resamples)
    return {
        "t_over_seeds": (per_seed.mean() - half, per_seed.mean() + half),
        "bootstrap_seeds": _percentile(seed_counts @ per_seed / seeds),
        "two_stage": tuple(log_ratio_interval(y, resamples, seed)),
        "bootstrap_episodes": _percentile(episode_counts @ y.mean(axis=0) / episodes),
    }


def coverage(seeds: int, episodes: int, args) -> dict:
    mu = args.typical + args.heavy_share * args.heavy_mean
    rng = np.random.default_rng([args.seed, seeds, episodes])
    covered = {m: 0 for m in METHODS}
    widths = {m: 0.0 for m in METHODS}
    for replication in range(args.replications):
        y = simulate(rng, seeds, episodes, args)
        for method, (low, high) in intervals(y, args.resamples, replication).items():
            covered[method] += low <= mu <= high
            widths[method] += high - low
    n = args.replications
    out = {"seeds": seeds, "episodes": episodes, "mu": mu}
    for method in METHODS:
        share = covered[method] / n
        out[method] = {"coverage": share, "mc_se": math.sqrt(share * (1 - share) / n),
                       "mean_width": widths[method] / n}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--designs", type=design, nargs="+", default=[(5, 48), (3, 16)],
                        help="SEEDSxEPISODES designs (default: 5x48 3x16)")
    parser.add_argument("--replications", type=int, default=1000, help="simulated sweeps per design")
    parser.add_argument("--resamples", type=int, default=2000, help="bootstrap draws per interval")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulation")
    parser.add_argument("--typical", type=float, default=0.0, help="a typical episode's mean log-ratio")
    parser.add_argument("--episode-sd", type=float, default=0.1, help="spread of typical episodes")
    parser.add_argument("--heavy-share", type=float, default=0.1, help="probability an episode is heavy")
    parser.add_argument("--heavy-mean", type=float, default=-0.8,
                        help="mean extra log-ratio of a heavy episode (exponential, sign kept)")
    parser.add_argument("--seed-sd", type=float, default=0.05, help="sd of a training seed's effect")
    parser.add_argument("--noise-sd", type=float, default=0.1, help="sd of the seed-by-episode rest")
    args = parser.parse_args()
    if args.replications < 1 or args.resamples < 1:
        parser.error("--replications and --resamples must be >= 1")
    if not 0 <= args.heavy_share <= 1:
        parser.error("--heavy-share must be in [0, 1]")
    started = time.perf_counter()
    rows = []
    for seeds, episodes in args.designs:
        rows.append(coverage(seeds, episodes, args))
        row = rows[-1]
        print(f"{seeds} seeds × {episodes} episodes (mu {row['mu']:+.3f}): " + ", ".join(
            f"{m} {100 * row[m]['coverage']:.1f}% ± {100 * row[m]['mc_se']:.1f} "
            f"(width {row[m]['mean_width']:.3f})" for m in METHODS), flush=True)
    summary = {"parameters": {k: v for k, v in vars(args).items() if k != "designs"},
               "nominal": 0.95, "designs": rows, "wall_seconds": round(time.perf_counter() - started, 1)}
    print(json.dumps(summary))


if __name__ == "__main__":
    sys.exit(run_script(main))
