"""The claims a scenario declares (``Scenario.claims``, beside the paper's table), checked on our
numbers.

A claim compares two methods' mean delays as a relative change, ours beside the paper's. On a set
of episodes scored episode by episode (the sealed test set) a claim is judged on the per-episode
log-ratio of the two methods' mean delays: its geometric-mean change exp(mean log-ratio) - 1, with a
95% bootstrap interval over episodes (``paired_change``) or, over training seeds scored on the same
episodes, over seeds and episodes together (``paired_change_seeds``). ``primary`` claims are the
paper's headline ones.
"""

from __future__ import annotations

import numpy as np

from hodt.scenarios import Claim, get


def paper_means(scenario: str) -> dict[str, float]:
    """The paper's mean delay of each method in the scenario's table (empty: not in the paper)."""
    return {name: row[0] for name, row in get(scenario).paper_table.items()}


def claims_for(scenario: str, methods) -> list[Claim]:
    """The claims of ``scenario`` that a set of scored methods can judge (a reproduction of the
    medium chain alone has no expert DT)."""
    return [claim for claim in get(scenario).claims if claim.applies(methods)]


def check_claims(scenario: str, methods: dict[str, dict]) -> list[dict]:
    """[{"text", "ours", "paper", "holds", "primary"}] with relative changes as fractions (0.05 = +5%), for
    the claims ``methods`` can judge."""
    ours_means = {name: stats.get("mean_ms") for name, stats in methods.items()}
    paper = paper_means(scenario)
    out = []
    for claim in claims_for(scenario, methods):
        ours = claim.relative(ours_means)
        out.append(
            {"text": claim.text, "ours": ours, "paper": claim.relative(paper), "holds": claim.holds(ours),
             "primary": claim.primary}
        )
    return out


def percent(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:+.1f}%"


def _delays(values, name: str) -> np.ndarray:
    """Each episode's mean delay as floats; a ValueError naming the first that is missing or not a
    positive number (no episode is dropped from a paired comparison)."""
    values = list(values)
    for index, value in enumerate(values):
        if value is None or not np.isfinite(float(value)) or float(value) <= 0:
            raise ValueError(f"{name}: episode {index} has mean delay {value!r}; a paired comparison "
                             "needs every episode's mean delay as a positive number")
    return np.array(values, dtype=float)


def _per_episode(names: tuple[str, ...], episodes: dict[str, list], pick) -> np.ndarray:
    """Each episode's mean delay of the worst (``pick=max``) or best (``min``) of ``names``."""
    rows = [_delays(episodes[name], name) for name in names]
    if len({row.size for row in rows}) > 1:
        raise ValueError(f"{', '.join(names)}: different numbers of episodes "
                         f"({', '.join(str(row.size) for row in rows)})")
    return pick(np.stack(rows), axis=0)


def _counts(rng: np.random.Generator, n: int, resamples: int) -> np.ndarray:
    """How often each of ``n`` items is drawn in each of ``resamples`` draws of n with replacement."""
    return rng.multinomial(n, np.full(n, 1.0 / n), size=resamples).astype(float)


def log_ratio_interval(log_ratio: np.ndarray, resamples: int = 10_000, seed: int = 0) -> list[float]:
    """95% percentile bootstrap interval of the mean of ``log_ratio`` (seeds × episodes, episodes
    crossed with seeds): each draw resamples the episodes with replacement, one resample shared by
    every seed, and, with more than one seed, the seeds with replacement; each seed keeps its own
    value on each drawn episode. With one seed this is the plain bootstrap over episodes."""
    log_ratio = np.asarray(log_ratio, dtype=float)
    seeds, episodes = log_ratio.shape
    rng = np.random.default_rng(seed)
    episode_counts = _counts(rng, episodes, resamples)
    if seeds == 1:
        means = episode_counts @ log_ratio[0] / episodes
    else:
        seed_counts = _counts(rng, seeds, resamples)
        means = np.einsum("bs,se,be->b", seed_counts, log_ratio, episode_counts) / (seeds * episodes)
    low, high = np.quantile(means, [0.025, 0.975])
    return [float(low), float(high)]


def _statistics(ours: np.ndarray, theirs: np.ndarray, resamples: int, seed: int) -> dict:
    """The paired statistics of two (seeds, episodes) arrays of positive mean delays."""
    if ours.shape != theirs.shape:
        raise ValueError(f"ours {ours.shape} and theirs {theirs.shape}: not the same seeds and episodes")
    if ours.size == 0:
        raise ValueError("a paired comparison needs at least one episode")
    ratio = ours / theirs
    log_ratio = np.log(ratio)
    low, high = log_ratio_interval(log_ratio, resamples, seed)
    return {"geometric": float(np.expm1(log_ratio.mean())),
            "ci95": [float(np.expm1(low)), float(np.expm1(high))],
            "mean_ratio": float(ratio.mean() - 1), "median": float(np.median(ratio) - 1),
            "seeds": int(ours.shape[0]), "episodes": int(ours.shape[1])}


def paired_interval(ours, theirs, resamples: int = 10_000, seed: int = 0) -> dict:
    """Two methods on the same episodes (each episode's mean delay, a positive number): the
    geometric-mean change exp(mean over episodes of log(ours / theirs)) - 1, its 95% bootstrap
    interval over episodes (percentile interval of the resampled mean log-ratio, transformed back),
    the mean of the ratios - 1 and their median - 1."""
    paired = _statistics(_delays(ours, "ours")[None], _delays(theirs, "theirs")[None], resamples, seed)
    del paired["seeds"]
    return paired


def paired_interval_seeds(ours, theirs, resamples: int = 10_000, seed: int = 0) -> dict:
    """``paired_interval`` over training seeds scored on the same episodes: ``ours`` and ``theirs``
    are (seeds, episodes) arrays, episode e the same episode in every seed. The geometric change is
    over every seed and episode; the interval comes from the two-stage bootstrap of
    ``log_ratio_interval`` (seeds and episodes resampled, the episodes shared by the seeds)."""
    ours, theirs = np.asarray(ours, dtype=object), np.asarray(theirs, dtype=object)
    if ours.ndim != 2 or theirs.ndim != 2:
        raise ValueError("per-seed paired values must be (seeds, episodes) arrays")
    ours = np.stack([_delays(row, f"ours, seed row {s}") for s, row in enumerate(ours)])
    theirs = np.stack([_delays(row, f"theirs, seed row {s}") for s, row in enumerate(theirs)])
    return _statistics(ours, theirs, resamples, seed)


def judge(claim: Claim, paired: dict) -> dict:
    """``paired`` with the claim's verdict: ``holds`` on the geometric change, ``robust`` when the
    whole interval is on the claim's side of its bound."""
    low, high = paired["ci95"]
    # robust: the end of the interval nearest the bound is on the claim's side too
    robust = claim.compare(high if claim.holds_if in ("<", "<=") else low)
    holds = claim.compare(paired["geometric"])
    return {**paired, "holds": bool(holds), "robust": bool(robust), "primary": claim.primary}


def _sides(claim: Claim, episodes: dict[str, list]) -> tuple[np.ndarray, np.ndarray]:
    """Per episode: the worst of the claim's methods and the best of its references."""
    references = claim.reference if isinstance(claim.reference, tuple) else (claim.reference,)
    return (_per_episode(claim.methods(episodes), episodes, np.max),
            _per_episode(references, episodes, np.min))


def paired_change(claim: Claim, episodes: dict[str, list], resamples: int = 10_000, seed: int = 0) -> dict:
    """The claim judged episode by episode (``paired_interval``, ``judge``): {"geometric", "ci95",
    "mean_ratio", "median", "episodes", "holds", "robust", "primary"}."""
    ours, theirs = _sides(claim, episodes)
    return judge(claim, paired_interval(ours, theirs, resamples, seed))


def paired_change_seeds(claim: Claim, per_seed: list[dict[str, list]], resamples: int = 10_000,
                        seed: int = 0) -> dict:
    """The claim over training seeds scored on the same episodes (``per_seed``: one name -> episodes
    mapping per seed; ``paired_interval_seeds``, ``judge``): {"geometric", "ci95", "mean_ratio",
    "median", "holds", "robust", "primary", "seeds", "episodes"}."""
    sides = [_sides(claim, episodes) for episodes in per_seed]
    if len({ours.size for ours, _ in sides}) > 1:
        raise ValueError(f"{claim.text}: the seeds were scored on different numbers of episodes")
    ours = np.stack([ours for ours, _ in sides])
    theirs = np.stack([theirs for _, theirs in sides])
    return judge(claim, _statistics(ours, theirs, resamples, seed))


def check_claims_paired(scenario: str, methods: dict[str, dict]) -> list[dict]:
    """Every claim of ``scenario`` on a set of episodes scored episode by episode (``methods``:
    name -> a row with ``episodes``, each episode's mean delay)."""
    episodes = {name: row["episodes"] for name, row in methods.items()}
    return [paired_change(claim, episodes) for claim in claims_for(scenario, methods)]
