"""How validation picks the policy a fine-tuning run keeps: each validated policy's score, and
whether it replaces the policy kept so far (``finetune.selection_rule``)."""

from __future__ import annotations

import numpy as np
from scipy import stats


def validation_score(returns: list, reference: list, criterion: str) -> float:
    """Higher is better. ``mean``: the mean return, dominated by the heaviest episode (returns are
    negative and scale with the load); ``relative``: the mean over episodes of return / |reference
    return|, the reference being the run's first policy, so that every episode weighs alike."""
    if criterion == "mean":
        return float(np.mean(returns))
    return float(np.mean([r / max(abs(ref), 1e-12) for r, ref in zip(returns, reference, strict=True)]))


def replaces(returns: list, score: float, kept: dict | None, f) -> bool:
    """Whether the policy that scored ``returns`` on the validation episodes (``score``) replaces
    the kept one (``kept``; None: nothing kept yet). ``best``: a higher score. ``paired``: safe
    policy improvement on the same episodes: every episode's cost (minus its return) at most
    ``selection_runaway_ratio`` times the kept policy's, and a one-sided paired t-test on the
    log cost ratios significant at ``selection_alpha``."""
    if kept is None:
        return True
    if f.selection_rule == "best":
        return score > kept["validation_score"]
    cost, kept_cost = (np.maximum(-np.asarray(values, dtype=float), 1e-12)
                       for values in (returns, kept["validation_returns"]))
    if np.any(cost > f.selection_runaway_ratio * kept_cost):
        return False
    test = stats.ttest_1samp(np.log(cost / kept_cost), 0.0, alternative="less")
    return bool(test.pvalue < f.selection_alpha)  # a NaN (no spread) keeps the kept policy
