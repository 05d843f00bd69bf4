"""The claim statistics: the per-episode log-ratio's geometric change with a bootstrap interval over
episodes for one run, and over seeds and episodes together for a sweep's seeds on the same episodes."""

from __future__ import annotations

import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

from hodt.errors import UserError
from hodt.report.claims import (
    check_claims,
    judge,
    log_ratio_interval,
    paired_change,
    paired_change_seeds,
    paired_interval,
    paired_interval_seeds,
)
from hodt.report.markdown import write_sweep_report
from hodt.reproduce.rescore import read_report
from hodt.reproduce.sweep import aggregate
from hodt.scenarios import SCENARIOS, Claim

BELOW = Claim("a below b", "a", "b", "<", 0.0, primary=True)
ABOVE = Claim("a above b", "a", "b", ">", 0.0)
TEN_BELOW = Claim("a at least 10% below b", "a", "b", "<=", -0.10)
KEYS = {"geometric", "ci95", "mean_ratio", "median", "episodes", "holds", "robust", "primary"}


def test_the_geometric_change_of_known_arrays():
    # ratios 1/2 and 2: the geometric change is 0, the mean of ratios +25%, the median +25%
    paired = paired_interval([2.0, 8.0], [4.0, 4.0])
    assert set(paired) == {"geometric", "ci95", "mean_ratio", "median", "episodes"}
    assert paired["geometric"] == pytest.approx(0.0, abs=1e-12)
    assert paired["mean_ratio"] == pytest.approx(0.25)
    assert paired["median"] == pytest.approx(0.25)
    assert paired["episodes"] == 2
    ratios = np.array([0.5, 0.9, 1.1, 0.8, 0.95])
    paired = paired_interval(10 * ratios, [10.0] * 5)
    assert paired["geometric"] == pytest.approx(np.exp(np.log(ratios).mean()) - 1, rel=1e-12)
    assert paired["median"] == pytest.approx(-0.1)


def test_a_heavy_episode_moves_the_mean_of_ratios_more_than_the_geometric_change():
    theirs = [10.0] * 10
    ours = [9.0] * 9 + [40.0]  # nine episodes 10% faster, one four times slower
    paired = paired_interval(ours, theirs)
    assert paired["mean_ratio"] == pytest.approx(0.21)
    assert paired["geometric"] == pytest.approx(np.exp((9 * np.log(0.9) + np.log(4.0)) / 10) - 1)
    assert paired["median"] == pytest.approx(-0.1)
    assert paired["geometric"] < paired["mean_ratio"]


def test_the_interval_contains_the_estimate_and_is_deterministic():
    rng = np.random.default_rng(3)
    ours, theirs = rng.lognormal(3, 0.5, 24), rng.lognormal(3, 0.5, 24)
    paired = paired_interval(ours, theirs)
    low, high = paired["ci95"]
    assert low < paired["geometric"] < high
    assert paired_interval(ours, theirs) == paired
    assert paired_interval(ours, theirs, seed=1)["ci95"] != paired["ci95"]
    assert paired_interval(list(ours), list(theirs))["ci95"] == paired["ci95"]


def test_holds_and_robust_are_judged_on_the_geometric_change_and_its_interval():
    def verdict(claim, geometric, low, high):
        judged = judge(claim, {"geometric": geometric, "ci95": [low, high]})
        return judged["holds"], judged["robust"]

    assert verdict(TEN_BELOW, -0.2, -0.3, -0.12) == (True, True)
    assert verdict(TEN_BELOW, -0.2, -0.3, -0.05) == (True, False)
    assert verdict(TEN_BELOW, -0.05, -0.3, 0.0) == (False, False)
    assert verdict(TEN_BELOW, -0.10, -0.2, -0.10) == (True, True)  # "<=": the bound itself holds
    assert verdict(BELOW, 0.0, -0.1, 0.0) == (False, False)  # "<": strict
    assert verdict(ABOVE, 0.1, 0.02, 0.3) == (True, True)  # ">": the low end must clear the bound
    assert verdict(ABOVE, 0.1, -0.02, 0.3) == (True, False)
    assert verdict(ABOVE, -0.1, -0.3, 0.05) == (False, False)
    assert judge(BELOW, {"geometric": -1.0, "ci95": [-1, -1]})["primary"] is True


def test_paired_change_returns_every_key_and_judges_on_the_geometric_change():
    # mean of ratios +7.5% (one heavy episode) but geometric change below 0: the claim holds
    episodes = {"a": [8.0] * 7 + [30.0], "b": [10.0] * 8}
    result = paired_change(BELOW, episodes)
    assert set(result) == KEYS
    assert result["mean_ratio"] > 0 > result["geometric"]
    assert result["holds"] and not result["robust"] and result["primary"]
    robust = paired_change(TEN_BELOW, {"a": [7.0, 7.5, 8.0, 7.2] * 4, "b": [10.0] * 16})
    assert robust["holds"] and robust["robust"] and robust["ci95"][1] <= -0.10 and not robust["primary"]


@pytest.mark.parametrize("bad", [None, 0.0, -1.0, float("nan")])
def test_an_episode_without_a_positive_delay_is_an_error_naming_it(bad):
    with pytest.raises(ValueError, match=r"b: episode 1 has mean delay"):
        paired_change(BELOW, {"a": [1.0, 2.0], "b": [1.0, bad]})
    with pytest.raises(ValueError, match=r"ours: episode 0"):
        paired_interval([bad, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"theirs, seed row 1: episode 0"):
        paired_interval_seeds([[1.0], [1.0]], [[1.0], [bad]])


def test_mismatched_episodes_are_an_error():
    with pytest.raises(ValueError, match="not the same seeds and episodes"):
        paired_interval([1.0, 2.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="different numbers of episodes"):
        paired_change(SCENARIOS["power"].claims[5],
                      {"dt_pretrained_expert": [1.0], "dt_finetuned_medium": [1.0, 2.0], "full_power": [2.0],
                       "delayed_itlinq": [2.0], "random_power": [2.0]})


def test_one_seed_of_the_two_stage_statistic_is_the_one_run_statistic():
    rng = np.random.default_rng(0)
    ours, theirs = rng.lognormal(3, 0.4, 16), rng.lognormal(3, 0.4, 16)
    one = paired_interval(ours, theirs)
    over = paired_interval_seeds(ours[None], theirs[None])
    assert over == {**one, "seeds": 1}


def test_the_two_stage_statistic_pools_every_seed_and_episode():
    ours = np.array([[8.0, 9.0, 30.0], [6.0, 9.0, 20.0]])
    theirs = np.array([[10.0, 10.0, 10.0], [10.0, 10.0, 10.0]])
    paired = paired_interval_seeds(ours, theirs)
    ratio = ours / theirs
    assert paired["geometric"] == pytest.approx(np.exp(np.log(ratio).mean()) - 1)
    assert paired["mean_ratio"] == pytest.approx(ratio.mean() - 1)
    assert paired["median"] == pytest.approx(np.median(ratio) - 1)
    assert paired["seeds"] == 2 and paired["episodes"] == 3
    assert paired["ci95"][0] < paired["geometric"] < paired["ci95"][1]
    assert paired_interval_seeds(ours, theirs) == paired


def _seeds_only(log_ratio: np.ndarray, resamples: int = 10_000) -> float:
    """Width of the percentile bootstrap over the seeds' means only (episodes held fixed)."""
    means = log_ratio.mean(axis=1)
    draws = np.random.default_rng(0).integers(means.size, size=(resamples, means.size))
    low, high = np.quantile(means[draws].mean(axis=1), [0.025, 0.975])
    return high - low


def test_shared_episode_effects_widen_the_two_stage_interval_beyond_seeds_only():
    rng = np.random.default_rng(1)
    seeds, episodes = 5, 32
    shared = rng.standard_normal(episodes) * 0.5  # every seed plays the same episodes
    log_ratio = -0.1 + 0.02 * rng.standard_normal((seeds, 1)) + shared + 0.02 * rng.standard_normal(
        (seeds, episodes))
    low, high = log_ratio_interval(log_ratio)
    assert high - low > 3 * _seeds_only(log_ratio)
    # the episodes' own spread sets it: about the interval of one seed's episodes
    one_low, one_high = log_ratio_interval(log_ratio[:1])
    assert 0.7 < (high - low) / (one_high - one_low) < 1.3
    # without shared episode effects the two agree more closely
    independent = -0.1 + 0.3 * rng.standard_normal((seeds, 1)) + 0.02 * rng.standard_normal((seeds, episodes))
    low, high = log_ratio_interval(independent)
    assert (high - low) < 1.5 * _seeds_only(independent)


def test_paired_change_seeds_takes_the_worst_dt_and_best_reference_per_seed_and_episode():
    claim = next(c for c in SCENARIOS["power"].claims if c.method == "worst_dt" and c.reference == "itlinq")
    assert not claim.primary
    per_seed = [
        {"dt_pretrained_expert": [5.0, 1.0], "dt_finetuned_medium": [1.0, 6.0], "itlinq": [10.0, 12.0]},
        {"dt_pretrained_expert": [2.0, 3.0], "dt_finetuned_medium": [4.0, 1.0], "itlinq": [10.0, 12.0]},
    ]
    result = paired_change_seeds(claim, per_seed)
    assert set(result) == KEYS | {"seeds"}
    ratio = np.array([[5 / 10, 6 / 12], [4 / 10, 3 / 12]])
    assert result["geometric"] == pytest.approx(np.exp(np.log(ratio).mean()) - 1)
    assert result["holds"] and result["seeds"] == 2 and result["episodes"] == 2


def test_the_primary_claims_are_the_papers_headline_ones():
    primary = {name: [c.text for c in scenario.claims if c.primary] for name, scenario in SCENARIOS.items()}
    assert primary == {
        "power": ["DT pretrained (Expert) within 10% of ideal WMMSE",
                  "fine-tuning improves the medium policy beyond its teacher "
                  "(at least 10% below delayed WMMSE)",
                  "fine-tuned (Medium) below pretrained (Medium)"],
        "beam": ["fine-tuning improves the medium policy beyond its teacher (at least 25% below max-gain)",
                 "fine-tuned (Medium) below pretrained (Medium)"],
    }
    beats = [c for c in SCENARIOS["power"].claims if c.method == "worst_dt"]
    assert [c.reference for c in beats] == [("full_power", "delayed_itlinq", "random_power"), "itlinq"]
    assert "delayed ITLinQ" in beats[0].text and "genie ITLinQ" in beats[1].text


def _seed_result(rng, test_episodes: int, base: np.ndarray) -> dict:
    """A reproduction's results.json as the sweep reads it, power's medium chain only."""
    names = ("full_power", "random_power", "itlinq", "wmmse", "delayed_wmmse", "dt_pretrained_medium",
             "dt_finetuned_medium")
    scale = {"full_power": 2.0, "random_power": 5.0, "itlinq": 1.8, "wmmse": 0.7, "delayed_wmmse": 1.0,
             "dt_pretrained_medium": 1.1, "dt_finetuned_medium": 0.85}
    test = {name: list(base * scale[name] * rng.lognormal(0, 0.05, test_episodes)) for name in names}
    methods = {name: {"mean_ms": float(np.mean(test[name][:1])), "p90_ms": 1.0, "p99_ms": 2.0,
                      "delivered": 10} for name in names}
    return {"methods": methods, "claims": check_claims("power", methods), "online_episodes": {"medium": 5},
            "test": {"seed": 0, "episodes": test_episodes, "slots": 24,
                     "methods": {name: {"mean_ms": float(np.mean(v)), "episodes": v}
                                 for name, v in test.items()}}}


def test_a_sweep_judges_every_claim_on_the_test_set_over_seeds_and_episodes(tmp_path):
    rng = np.random.default_rng(5)
    base = rng.lognormal(3.5, 0.8, 12)  # the test episodes, shared by the seeds
    results = [_seed_result(rng, 12, base) for _ in range(3)]
    results[1]["policies"] = {"dt_finetuned_medium": {"folder": "policies/dt_finetuned_medium",
                                                      "model_sha256": "ab"}}
    summary = aggregate("power", "quick", [0, 1, 2], results)
    # the layout of a report's: name -> its folder, here relative to the sweep's
    shipped = {"folder": "seed_1/policies/dt_finetuned_medium", "model_sha256": "ab"}
    assert summary["policies"] == {"seed_1/dt_finetuned_medium": shipped}
    judged = [c for c in summary["claims"] if "over_seeds" in c]
    assert len(judged) == len(summary["claims"]) == 4  # no expert chain; no delayed ITLinQ scored
    for claim in judged:
        test = claim["over_seeds"]
        assert {"geometric", "ci95", "mean_ratio", "median", "holds", "robust", "primary", "seeds",
                "episodes"} <= set(test)
        assert test["seeds"] == 3 and test["episodes"] == 12 and len(test["per_seed"]) == 3
        episodes = [{n: r["test"]["methods"][n]["episodes"] for n in r["test"]["methods"]} for r in results]
        source = next(c for c in SCENARIOS["power"].claims if c.text == claim["text"])
        assert test == {**paired_change_seeds(source, episodes), "per_seed": test["per_seed"],
                        "seed_spread": test["seed_spread"]}
        assert test["per_seed"][0]["geometric"] == paired_change(source, episodes[0])["geometric"]
    below = next(c for c in judged if c["text"] == "fine-tuned (Medium) below pretrained (Medium)")
    assert below["primary"] and below["over_seeds"]["primary"]
    assert below["over_seeds"]["holds"] and below["over_seeds"]["robust"]
    write_sweep_report(summary, tmp_path)
    report = (tmp_path / "sweep.md").read_text()
    assert "two-stage bootstrap" in report and "**primary**" in report
    assert f"{100 * below['over_seeds']['geometric']:+.1f}%" in report
    assert json.loads((tmp_path / "results.json").read_text()) == json.loads(json.dumps(summary))
    with pytest.raises(UserError, match="sweep's summary; give one of its seeds' folders"):
        read_report(tmp_path)
    results[1]["test"]["episodes"] = 11
    with pytest.raises(ValueError, match="test sets differ"):
        aggregate("power", "quick", [0, 1, 2], results)


def test_a_sweep_reports_each_seed_against_its_start_and_the_runaways(tmp_path):
    rng = np.random.default_rng(6)
    base = rng.lognormal(3.5, 0.8, 12)
    results = [_seed_result(rng, 12, base) for _ in range(3)]
    methods = [r["test"]["methods"] for r in results]
    # seed 1 kept its start
    methods[1]["dt_finetuned_medium"]["episodes"] = list(methods[1]["dt_pretrained_medium"]["episodes"])
    worse = np.array(methods[2]["dt_pretrained_medium"]["episodes"]) * rng.lognormal(0.2, 0.05, 12)
    worse[3] = 2.5 * methods[2]["delayed_wmmse"]["episodes"][3]  # one runaway episode
    methods[2]["dt_finetuned_medium"]["episodes"] = list(worse)
    summary = aggregate("power", "quick", [0, 1, 2], results)
    medium = summary["against_start"]["medium"]
    assert list(summary["against_start"]) == ["medium"] and medium["teacher"] == "delayed_wmmse"
    first, kept, third = medium["per_seed"]
    assert first["geometric"] < 0 and first["p_worse"] > 0.5 and not first["worse"] and not first["runaway"]
    assert kept["geometric"] == 0.0 and kept["p_worse"] is None and not kept["worse"]
    assert third["worse"] and third["p_worse"] < 0.05 and third["runaway"]
    assert third["worst_vs_teacher"] == pytest.approx(2.5)
    assert not medium["never_worse"] and not medium["no_runaway"]
    ratio = np.log(np.array(worse) / np.array(methods[2]["dt_pretrained_medium"]["episodes"]))
    assert third["geometric"] == pytest.approx(np.expm1(ratio.mean()))
    headline = next(c for c in summary["claims"] if "beyond its teacher" in c["text"])["over_seeds"]
    changes = [one["geometric"] for one in headline["per_seed"]]
    assert headline["seed_spread"] == pytest.approx(max(changes) - min(changes))
    write_sweep_report(summary, tmp_path)
    report = (tmp_path / "sweep.md").read_text()
    assert "## Fine-tuning against its start (sealed test set)" in report
    assert "never worse than its start: no; no runaway episode: no" in report
    assert "| medium | 1 | +0.0% |" in report and "| none |" in report
    assert "![every change on the test set" in report
    assert (tmp_path / "figures" / "changes_over_seeds.png").is_file()


def test_the_coverage_study_runs_and_the_two_stage_interval_covers_best(capsys, monkeypatch):
    script = Path(__file__).parents[1] / "research" / "sweep_interval_coverage.py"
    monkeypatch.setattr(sys, "argv", [str(script), "--designs", "4x24", "--replications", "150",
                                      "--resamples", "500"])
    with pytest.raises(SystemExit) as exit_code:
        runpy.run_path(str(script), run_name="__main__")
    assert exit_code.value.code == 0
    (design,) = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["designs"]
    coverage = {m: design[m]["coverage"] for m in ("t_over_seeds", "bootstrap_seeds", "two_stage")}
    assert coverage["two_stage"] > coverage["t_over_seeds"] > coverage["bootstrap_seeds"]
    assert coverage["two_stage"] > 0.8
