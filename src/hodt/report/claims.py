"""The paper's tables (II and III) and the claims its evaluation makes, checked on our numbers.

A claim compares two methods' mean delays as a relative change, ours beside the paper's.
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
            "DT pretrained (Expert) within 10% of ideal WMMSE", "dt_pretrained_expert", "wmmse", "<=", 0.10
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
        ),
        Claim(
            "fine-tuned (Medium) below pretrained (Medium)",
            "dt_finetuned_medium",
            "dt_pretrained_medium",
            "<",
            0.0,
        ),
        Claim(
            "every DT variant beats full power, ITLinQ and random power",
            "worst_dt",
            ("full_power", "itlinq", "random_power"),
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
    """[{"text", "ours", "paper", "holds"}] with relative changes as fractions (0.05 = +5%), for
    the claims ``methods`` can judge."""
    ours_means = {name: stats.get("mean_ms") for name, stats in methods.items()}
    paper = paper_means(scenario)
    out = []
    for claim in claims_for(scenario, methods):
        ours = claim.relative(ours_means)
        out.append(
            {"text": claim.text, "ours": ours, "paper": claim.relative(paper), "holds": claim.holds(ours)}
        )
    return out


def percent(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:+.1f}%"


def _per_episode(names: tuple[str, ...], episodes: dict[str, list], pick) -> np.ndarray:
    """Each episode's mean delay of the worst (``pick=max``) or best (``min``) of ``names``; NaN
    where one of them delivered nothing."""
    rows = np.array([[np.nan if v is None else v for v in episodes[name]] for name in names], dtype=float)
    return pick(rows, axis=0)


def paired_interval(ours, theirs, resamples: int = 10_000, seed: int = 0) -> dict:
    """Mean over episodes of the relative change ours / theirs - 1 (each episode's mean delay,
    None where nothing was delivered), its 95% bootstrap interval and its median over episodes."""
    ours = np.array([np.nan if v is None else v for v in ours], dtype=float)
    theirs = np.array([np.nan if v is None else v for v in theirs], dtype=float)
    change = ours / theirs - 1
    change = change[np.isfinite(change)]
    if change.size == 0:
        return {"value": None, "ci95": None, "median": None, "episodes": 0}
    draws = np.random.default_rng(seed).integers(change.size, size=(resamples, change.size))
    low, high = np.quantile(change[draws].mean(axis=1), [0.025, 0.975])
    return {"value": float(change.mean()), "ci95": [float(low), float(high)],
            "median": float(np.median(change)), "episodes": int(change.size)}


def paired_change(claim: Claim, episodes: dict[str, list], resamples: int = 10_000, seed: int = 0) -> dict:
    """The claim judged episode by episode (``paired_interval``): ``holds`` on the point estimate,
    ``robust`` when the whole interval agrees."""
    methods = claim.methods(episodes)
    references = claim.reference if isinstance(claim.reference, tuple) else (claim.reference,)
    paired = paired_interval(_per_episode(methods, episodes, np.max),
                             _per_episode(references, episodes, np.min), resamples, seed)
    if paired["value"] is None:
        return {**paired, "holds": False, "robust": False}
    low, high = paired["ci95"]
    compare = _COMPARE[claim.holds_if]
    # robust: the end of the interval nearest the bound is on the claim's side too
    robust = compare(high, claim.bound) if claim.holds_if in ("<", "<=") else compare(low, claim.bound)
    holds = bool(compare(paired["value"], claim.bound))
    return {**paired, "holds": holds, "robust": bool(robust)}


def check_claims_paired(scenario: str, methods: dict[str, dict]) -> list[dict]:
    """Every claim of ``scenario`` on a set of episodes scored episode by episode (``methods``:
    name -> a row with ``episodes``, each episode's mean delay)."""
    episodes = {name: row["episodes"] for name, row in methods.items()}
    return [paired_change(claim, episodes) for claim in claims_for(scenario, methods)]
