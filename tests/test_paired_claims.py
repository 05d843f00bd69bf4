"""Claims on the test set are judged episode by episode: geometric-mean change, bootstrap interval,
mean of ratios, median."""

import numpy as np
import pytest

from hodt.report.claims import paired_change
from hodt.scenarios import SCENARIOS, Claim

BELOW = Claim("a below b", "a", "b", "<", 0.0)
TEN_PERCENT_BELOW = Claim("a at least 10% below b", "a", "b", "<=", -0.10)


def test_the_value_is_the_geometric_mean_of_the_per_episode_ratios():
    episodes = {"a": [8.0, 9.0, 12.0], "b": [10.0, 10.0, 10.0]}
    result = paired_change(BELOW, episodes)
    assert result["episodes"] == 3
    assert result["geometric"] == pytest.approx(np.exp(np.mean(np.log([0.8, 0.9, 1.2]))) - 1)
    assert result["mean_ratio"] == pytest.approx(np.mean([-0.2, -0.1, 0.2]))
    assert result["median"] == pytest.approx(-0.1)
    low, high = result["ci95"]
    assert low <= result["geometric"] <= high
    assert result["holds"] and not result["robust"]  # the interval reaches above 0


def test_an_episode_without_a_delay_is_an_error_not_dropped():
    with pytest.raises(ValueError, match="a: episode 3"):
        paired_change(BELOW, {"a": [8.0, 9.0, 12.0, None], "b": [10.0] * 4})


def test_robust_needs_the_whole_interval_on_the_claims_side():
    episodes = {"a": [7.0, 7.5, 8.0, 7.2] * 4, "b": [10.0] * 16}
    result = paired_change(TEN_PERCENT_BELOW, episodes)
    assert result["holds"] and result["robust"] and result["ci95"][1] <= -0.10


def test_a_policy_equal_to_its_reference_is_not_below_it():
    result = paired_change(BELOW, {"a": [10.0, 12.0], "b": [10.0, 12.0]})
    assert result["geometric"] == 0.0 and not result["holds"] and not result["robust"]


def test_worst_dt_and_the_best_reference_are_taken_per_episode():
    claim = next(c for c in SCENARIOS["power"].claims if c.method == "worst_dt")
    dts = {"dt_pretrained_expert": [5.0, 1.0], "dt_finetuned_expert": [1.0, 1.0],
           "dt_pretrained_medium": [1.0, 6.0], "dt_finetuned_medium": [1.0, 1.0]}
    references = {"full_power": [10.0, 20.0], "delayed_itlinq": [20.0, 12.0], "random_power": [30.0, 30.0]}
    result = paired_change(claim, {**dts, **references})
    assert result["mean_ratio"] == pytest.approx(np.mean([5 / 10 - 1, 6 / 12 - 1]))
    assert result["geometric"] == pytest.approx(np.sqrt(5 / 10 * 6 / 12) - 1)
