"""The paper's tables (II and III) and the claims its evaluation makes, checked on our numbers.

A claim compares two methods' mean delays as a relative change, ours beside the paper's. On a set
of episodes scored episode by episode (the sealed test set) a claim is judged on the per-episode
log-ratio of the two methods' mean delays: its geometric-mean change exp(mean log-ratio) - 1, with a
95% bootstrap interval over episodes (``paired_change``) or, over training seeds scored on the same
episodes, over seeds and episodes together (``paired_change_seeds``). ``primary`` claims are the
paper's headline ones.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import numpy as np

# Table II (power allocation) and Table III (beamforming): mean, 90th and 99th percentile (ms).
# Table III's "ideal WMMSE (Expert)" row is the coordinate-descent expert.
PAPER_TABLES: dict[str, dict[str, tuple[float, float, float]]] = {
    "power": {
        "full_power": (96.4, 273.2, 1029.2),
        "random_power": (468.2, 1984.5, 5362.8),
        "itlinq": (104.1, 210.2, 1501.6),
        "wmmse": (30.5, 72.4, 151.7),
        "delayed_wmmse": (44.1, 109.7, 252.3),
        "dt_pretrained_expert": (31.8, 77.3, 182.6),
        "dt_finetuned_expert": (31.8, 77.3, 182.6),
        "dt_pretrained_medium": (44.8, 110.3, 252.0),
        "dt_finetuned_medium": (37.0, 84.1, 221.7),
    },
    "beam": {
        "random": (3097.8, 6241.9, 7324.9),
        "max_gain": (76.2, 186.4, 344.3),
        "coordinate_descent": (17.6, 53.8, 121.5),
        "dt_pretrained_expert": (31.6, 86.1, 184.4),
        "dt_finetuned_expert": (31.6, 86.1, 184.4),
        "dt_pretrained_medium": (82.7, 204.2, 363.3),
        "dt_finetuned_medium": (49.5, 113.4, 291.4),
    },
}

LABELS = {
    "full_power": "full power",
    "random_power": "random power",
    "itlinq": "ITLinQ",
    "delayed_itlinq": "delayed ITLinQ",
    "itlinq_own_snr": "ITLinQ (own SNR)",
    "wmmse": "ideal WMMSE (Expert)",
    "delayed_wmmse": "delayed WMMSE (Medium)",
    "random": "random",
    "max_gain": "max-gain (Medium)",
    "coordinate_descent": "coordinate descent (Expert)",
    "exhaustive": "exhaustive search",
    "dt_pretrained_expert": "DT pretrained (Expert)",
    "dt_finetuned_expert": "DT fine-tuned (Expert)",
    "dt_pretrained_medium": "DT pretrained (Medium)",
    "dt_finetuned_medium": "DT fine-tuned (Medium)",
}

DT_METHODS = ("dt_pretrained_expert", "dt_finetuned_expert", "dt_pretrained_medium", "dt_finetuned_medium")


@dataclass(frozen=True)
class Claim:
    text: str
    method: str  # ours = mean(method) / mean(reference) - 1
    reference: str | tuple[str, ...]  # a tuple: the best (lowest) of these; for `method`, the worst DT
    holds_if: str  # "<", "<=", ">" or ">=" against `bound`; "below" and "beats" are strict
    bound: float
    primary: bool = False  # one of the paper's headline claims

    def methods(self, present) -> tuple[str, ...]:
        """The methods on the claim's left side among ``present``: every DT there for
        ``worst_dt``."""
        return tuple(m for m in DT_METHODS if m in present) if self.method == "worst_dt" else (self.method,)

    def applies(self, present) -> bool:
        """Whether a set of scored methods has everything the claim compares."""
        references = self.reference if isinstance(self.reference, tuple) else (self.reference,)
        compared = (*self.methods(present), *references)
        return bool(self.methods(present)) and all(m in present for m in compared)

    def relative(self, means: dict[str, float | None]) -> float | None:
        values = [means.get(m) for m in self.methods(means)]
        references = [
            means.get(r) for r in (self.reference if isinstance(self.reference, tuple) else (self.reference,))
        ]
        if not values or any(v is None for v in values + references):
            return None
        return max(values) / min(references) - 1.0

    def holds(self, relative: float | None) -> bool:
        if relative is None:
            return False
        return _COMPARE[self.holds_if](relative, self.bound)


_COMPARE = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge}


CLAIMS: dict[str, list[Claim]] = {
    "power": [
        Claim(
            "DT pretrained (Expert) within 10% of ideal WMMSE",
            "dt_pretrained_expert",
            "wmmse",
            "<=",
            0.10,
            primary=True,
        ),
        Claim(
            "DT pretrained (Medium) within 10% of delayed WMMSE",
            "dt_pretrained_medium",
            "delayed_wmmse",
            "<=",
            0.10,
        ),
        Claim(
            "fine-tuning does not degrade the expert policy (within 3%)",
            "dt_finetuned_expert",
            "dt_pretrained_expert",
            "<=",
            0.03,
        ),
        Claim(
            "fine-tuning improves the medium policy beyond its teacher (at least 10% below delayed WMMSE)",
            "dt_finetuned_medium",
            "delayed_wmmse",
            "<=",
            -0.10,
            primary=True,
        ),
        Claim(
            "fine-tuned (Medium) below pretrained (Medium)",
            "dt_finetuned_medium",
            "dt_pretrained_medium",
            "<",
            0.0,
            primary=True,
        ),
        # ITLinQ on the previous slot's gains: the information the medium chain acts on
        Claim(
            "every DT variant beats full power, delayed ITLinQ and random power",
            "worst_dt",
            ("full_power", "delayed_itlinq", "random_power"),
            "<",
            0.0,
        ),
        Claim(
            "every DT variant beats the genie ITLinQ (current global gains)",
            "worst_dt",
            "itlinq",
            "<",
            0.0,
        ),
    ],
    "beam": [
        Claim(
            "DT pretrained (Medium) within 15% of max-gain", "dt_pretrained_medium", "max_gain", "<=", 0.15
        ),
        Claim(
            "fine-tuning improves the medium policy beyond its teacher (at least 25% below max-gain)",
            "dt_finetuned_medium",
            "max_gain",
            "<=",
            -0.25,
            primary=True,
        ),
        Claim(
            "fine-tuning does not degrade the expert policy (within 3%)",
            "dt_finetuned_expert",
            "dt_pretrained_expert",
            "<=",
            0.03,
        ),
        Claim(
            "fine-tuned (Medium) below pretrained (Medium)",
            "dt_finetuned_medium",
            "dt_pretrained_medium",
            "<",
            0.0,
            primary=True,
        ),
        Claim(
            "DT pretrained (Expert) stays above the centralized expert (the partial-information gap)",
            "dt_pretrained_expert",
            "coordinate_descent",
            ">",
            0.0,
        ),
    ],
}


def paper_means(scenario: str) -> dict[str, float]:
    return {name: row[0] for name, row in PAPER_TABLES[scenario].items()}


def claims_for(scenario: str, methods) -> list[Claim]:
    """The claims of ``scenario`` that a set of scored methods can judge (a reproduction of the
    medium chain alone has no expert DT)."""
    return [claim for claim in CLAIMS[scenario] if claim.applies(methods)]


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
    compare = _COMPARE[claim.holds_if]
    # robust: the end of the interval nearest the bound is on the claim's side too
    robust = compare(high, claim.bound) if claim.holds_if in ("<", "<=") else compare(low, claim.bound)
    holds = compare(paired["geometric"], claim.bound)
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
