"""``hodt study scale|load|channel``: a reproduction's DTs scored where the network moved."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import hodt.reproduce.study as study
from hodt.cli import main
from hodt.envs.seeding import sealed_test_scoring
from hodt.errors import UserError
from hodt.evaluate.scoring import score_baseline, score_run
from hodt.reproduce.pipeline import reproduce
from hodt.scenarios import SCENARIOS, load_config

REPRODUCE = {
    "reproduce.dataset_episodes": 2,
    "baselines.wmmse_max_iters": 10,
    "reproduce.held_out_episodes": 2,
    "reproduce.test_episodes": 3,
}


@pytest.fixture(scope="module")
def tiny(tiny_config):
    return tiny_config.but(**REPRODUCE)


def power_config(tiny, **extra):
    """The tiny config as the command line resolves it for power (the scenario's layer included)."""
    return load_config("quick", {**tiny.overrides, **extra}, "power")


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory, tiny):
    out = tmp_path_factory.mktemp("study") / "power"
    reproduce("power", power_config(tiny), 0, out, "cpu", preset="tiny", show_progress=False)
    return out


@pytest.fixture(scope="module")
def scale(reproduction, tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("scale")
    summary = study.run_study("scale", "power", power_config(tiny), 0, reproduction, [2], out, "cpu",
                              "hodt study scale")
    return out, summary


@pytest.mark.slow
def test_the_trained_condition_is_the_reproductions_test_set(scale, reproduction):
    out, summary = scale
    assert [row["value"] for row in summary["conditions"]] == [1, 2]
    assert [row["axis"] for row in summary["conditions"]] == [7, 19]
    trained = summary["conditions"][0]
    assert trained["trained"] and not summary["conditions"][1]["trained"]
    (test_json,) = reproduction.glob("stages/test-*/test.json")
    saved = json.loads(test_json.read_text())["methods"]
    for name, row in trained["methods"].items():
        assert row == saved[name], name
    assert set(trained["methods"]) == {*SCENARIOS["power"].studied_baselines, *study.dt_stages()}


@pytest.mark.slow
def test_a_moved_condition_equals_scoring_there_independently(scale, reproduction, tiny):
    _, summary = scale
    moved = summary["conditions"][1]
    config = power_config(tiny, **{"power.rings": 2})
    r = config.reproduce
    (model,) = reproduction.glob("stages/finetune-medium-*/model.pt")
    with sealed_test_scoring():  # the test plays the study's sealed episodes again, as the study does
        alone = score_run(model, config, r.test_seed, r.test_episodes, "cpu", purpose="test")
        wmmse = score_baseline(config, SCENARIOS["power"], "delayed_wmmse", r.test_seed, r.test_episodes,
                               "cpu", purpose="test")
    assert moved["methods"]["dt_finetuned_medium"] == alone
    assert moved["methods"]["delayed_wmmse"] == wmmse
    versus = moved["versus_teacher"]["dt_finetuned_medium"]
    assert versus["reference"] == "delayed_wmmse"
    ratio = np.array(alone["episodes"]) / np.array(wmmse["episodes"])
    assert versus["mean_ratio"] == pytest.approx(np.mean(ratio - 1), rel=1e-12)
    assert versus["geometric"] == pytest.approx(np.exp(np.mean(np.log(ratio))) - 1, rel=1e-12)
    low, high = versus["ci95"]
    assert low <= versus["geometric"] <= high


@pytest.mark.slow
def test_channel_study_scores_the_dts_on_a_3gpp_channel(reproduction, tiny, tmp_path):
    pytest.importorskip("sionna", reason="the extra sionna is not installed")
    out = tmp_path / "channel"
    summary = study.run_study("channel", "power", power_config(tiny), 0, reproduction, ["umi"], out, "cpu",
                              "hodt study channel")
    conditions = [(row["value"], row["trained"]) for row in summary["conditions"]]
    assert conditions == [("paper", True), ("umi", False)]
    umi = summary["conditions"][1]
    config = power_config(tiny, **{"power.channel": "umi"})
    with sealed_test_scoring():
        wmmse = score_baseline(config, SCENARIOS["power"], "delayed_wmmse", config.reproduce.test_seed,
                               config.reproduce.test_episodes, "cpu", purpose="test")
    assert umi["methods"]["delayed_wmmse"] == wmmse
    assert umi["methods"]["delayed_wmmse"] != summary["conditions"][0]["methods"]["delayed_wmmse"]
    assert "| large-scale channel | paper (trained) | umi |" in (out / "study.md").read_text()
    assert (out / "figures" / "study.png").is_file()
    ledger = [json.loads(line) for line in (out / "test-ledger.jsonl").read_text().splitlines()]
    assert [line["what"] for line in ledger] == ["hodt study: condition channel=umi"]


@pytest.mark.slow
def test_a_report_that_ships_its_policies_is_studied_as_its_reproduction(scale, reproduction, tiny, tmp_path):
    report = tmp_path / "report"
    report.mkdir()
    shutil.copy(reproduction / "results.json", report)
    shutil.copytree(reproduction / "policies", report / "policies")
    _, summary = scale
    again = study.run_study("scale", "power", power_config(tiny), 0, report, [2], tmp_path / "out", "cpu",
                            "hodt study scale")
    for mine, theirs in zip(again["conditions"], summary["conditions"], strict=True):
        for name in theirs["methods"]:
            assert mine["methods"][name] == theirs["methods"][name], (mine["value"], name)
    with pytest.raises(UserError, match="made with another config"):
        study.run_study("scale", "power", power_config(tiny, **{"finetune.lambda_rl": 2.0}), 0, report, [2],
                        tmp_path / "other", "cpu", "hodt study scale")


@pytest.mark.slow
def test_report_figure_and_a_rerun_that_scores_nothing(scale, reproduction, tiny, monkeypatch):
    out, summary = scale
    report = (out / "study.md").read_text()
    assert (out / "figures" / "study.png").is_file()
    assert "| cells | 7 (trained) | 19 |" in report and "DT fine-tuned (Medium) vs delayed WMMSE" in report

    def no_scoring(*args, **kwargs):
        raise AssertionError("a cached condition was scored again")

    monkeypatch.setattr(study, "score_methods", no_scoring)
    again = study.run_study("scale", "power", power_config(tiny), 0, reproduction, [2], out, "cpu",
                            "hodt study scale")
    assert again["conditions"] == summary["conditions"]
    # a condition scored under another config is scored again
    moved = out / "conditions" / "rings=2.json"
    saved = json.loads(moved.read_text())
    moved.write_text(json.dumps({**saved, "config": {}}))
    calls = []
    monkeypatch.setattr(study, "score_methods", lambda *args, **kw: calls.append(args) or saved["methods"])
    study.run_study("scale", "power", power_config(tiny), 0, reproduction, [2], out, "cpu", "hodt study")
    assert len(calls) == 1 and json.loads(moved.read_text())["config"] == saved["config"]
    # a DT whose model file changed is scored again alone, the other methods kept
    stale = "dt_finetuned_medium"
    saved = json.loads(moved.read_text())
    moved.write_text(json.dumps({**saved, "models": {**saved["models"], stale: "another model"}}))
    calls.clear()
    monkeypatch.setattr(study, "score_methods", lambda *args, **kw: calls.append(args)
                        or {stale: {**saved["methods"][stale], "mean_ms": -1.0}})
    study.run_study("scale", "power", power_config(tiny), 0, reproduction, [2], out, "cpu", "hodt study")
    assert [(list(c[2]), list(c[3])) for c in calls] == [([], [stale])]
    rescored = json.loads(moved.read_text())
    assert rescored["models"] == saved["models"] and rescored["methods"][stale]["mean_ms"] == -1.0
    assert {k: v for k, v in rescored["methods"].items() if k != stale} == \
        {k: v for k, v in saved["methods"].items() if k != stale}


@pytest.mark.slow
def test_load_study_from_the_command_line(reproduction, tiny, tmp_path, capsys):
    args = ["study", "load", "power", "--reproduction", str(reproduction), "--at", "40"]
    assert main([*args, "--out", str(tmp_path), *tiny.sets()]) == 0
    summary = json.loads((tmp_path / "study.json").read_text())
    assert [row["value"] for row in summary["conditions"]] == [25.0, 40.0]
    assert summary["field"] == "power.traffic.arrival_rate_pps"
    assert "hodt study load" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, needle",
    [
        (["scale", "power", "--reproduction", "{missing}"], "--reproduction"),
        (["scale", "power", "--reproduction", "{run}", "--set", "pretrain.seed=1"], "no finished"),
        (["scale", "beam", "--reproduction", "{run}"], "supports power"),
        (["scale", "power", "--reproduction", "{run}", "--at", "19"], "power.rings=19"),
    ],
)
@pytest.mark.slow
def test_bad_inputs_exit_2_and_write_nothing(args, needle, reproduction, tiny, tmp_path, capsys):
    filled = [a.format(missing=tmp_path / "nowhere", run=reproduction) for a in args]
    out = tmp_path / "out"
    assert main(["study", *filled, "--out", str(out), *tiny.sets()]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_default_conditions():
    assert study.STUDIES["scale"].default_values(2) == [3, 4, 6]  # 37, 61 and 127 cells
    assert study.STUDIES["load"].default_values(25.0) == [15.0, 20.0, 30.0]  # power's trained load
    assert study.STUDIES["load"].default_values(10.0) == [6.0, 8.0, 12.0]  # beam's


@pytest.fixture(scope="module")
def adapted(reproduction, tiny, tmp_path_factory):
    """The reproduction's pretrained medium DT fine-tuned for one iteration on the 19-cell network."""
    from hodt.train.finetune import finetune

    run = tmp_path_factory.mktemp("adapted") / "medium-rings-2"
    (pretrained,) = reproduction.glob("stages/pretrain-medium-*")
    finetune(power_config(tiny, **{"finetune.iterations": 1}), run, "cpu", pretrained=pretrained,
             moved={"power.rings": "2"})
    return run


@pytest.mark.slow
def test_a_dt_fine_tuned_where_the_network_moved_is_scored_there(scale, reproduction, adapted, tiny,
                                                                  tmp_path):
    _, plain = scale
    summary = study.run_study("scale", "power", power_config(tiny), 0, reproduction, [2], tmp_path, "cpu",
                              "hodt study scale", adapted=[adapted])
    trained, moved = summary["conditions"]
    assert "dt_adapted_medium" not in trained["methods"] and trained["adapted"] == []
    config = power_config(tiny, **{"power.rings": 2})
    r = config.reproduce
    with sealed_test_scoring():
        alone = score_run(adapted / "model.pt", config, r.test_seed, r.test_episodes, "cpu", purpose="test")
    assert moved["methods"]["dt_adapted_medium"] == alone
    assert {k: v for k, v in moved["methods"].items() if k != "dt_adapted_medium"} == \
        plain["conditions"][1]["methods"]
    (row,) = moved["adapted"]
    budget = json.loads((adapted / "summary.json").read_text())["online_episodes"]
    assert row["online_episodes"] == budget["total"]
    assert isinstance(row["online_episodes"], int)
    by_hand = np.mean(np.array(alone["episodes"])
                      / np.array(moved["methods"]["dt_finetuned_medium"]["episodes"]) - 1)
    assert row["versus_finetuned"]["mean_ratio"] == pytest.approx(by_hand, rel=1e-12)
    assert row["teacher"] == "delayed_wmmse" and row["versus_pretrained"]["geometric"] is not None
    report = (tmp_path / "study.md").read_text()
    assert "## Fine-tuned where the network moved" in report and "DT fine-tuned here (Medium)" in report


@pytest.mark.slow
def test_an_adapted_run_must_have_moved_the_studied_field(reproduction, adapted, tiny, tmp_path, capsys):
    args = ["study", "load", "power", "--reproduction", str(reproduction), "--adapted", str(adapted)]
    out = tmp_path / "out"
    assert main([*args, "--out", str(out), *tiny.sets()]) == 2
    err = capsys.readouterr().err.strip()
    assert "without moving power.traffic.arrival_rate_pps" in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_a_cached_config_matches_as_stage_keys_compare():
    """Fields at their neutral value (or added since, at their default) do not make scores stale."""
    from hodt import config as configuration

    condition = load_config("paper", {}, "power")
    saved = configuration.to_dict(condition)
    assert configuration.computed_under(saved, condition)
    older = {**saved, "evaluation": {k: v for k, v in saved["evaluation"].items() if k != "batch_gib"},
             "baselines": {k: v for k, v in saved["baselines"].items() if k != "wmmse_polish_sweeps"}}
    assert configuration.computed_under(older, condition)
    polished = load_config("paper", {"baselines.wmmse_polish_sweeps": 10}, "power")
    assert not configuration.computed_under(saved, polished)
    assert not configuration.computed_under(None, condition)
    assert not configuration.computed_under({"power": {"rings": -1}}, condition)
