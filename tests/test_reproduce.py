"""``hodt reproduce`` and ``hodt sweep`` end to end on a tiny preset: artifacts, caching, resume."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

import hodt.reproduce.pipeline as pipeline
from hodt import config as configuration
from hodt.cli import main
from hodt.errors import UserError
from hodt.evaluate import ledger
from hodt.files import file_sha256
from hodt.report.claims import check_claims
from hodt.reproduce.pipeline import reproduce
from hodt.reproduce.rescore import rescore
from hodt.reproduce.sweep import aggregate, interval
from hodt.scenarios import SCENARIOS

# what the reproduction adds to the shared tiny config: a few episodes per dataset, short baselines
REPRODUCE = {
    "reproduce.dataset_episodes": 2,
    "baselines.wmmse_max_iters": 10,
    "baselines.descent_max_sweeps": 3,
    "reproduce.held_out_episodes": 3,
    "reproduce.test_episodes": 4,
}
STAGES = [
    "baselines",
    "collect-expert",
    "collect-medium",
    "pretrain-expert",
    "pretrain-medium",
    "finetune-expert",
    "finetune-medium",
    "held-out",
    "test",
]


@pytest.fixture(scope="module")
def tiny(tiny_config):
    return tiny_config.but(**REPRODUCE)


@pytest.fixture(scope="module")
def power_run(tmp_path_factory, tiny):
    out = tmp_path_factory.mktemp("reproduce") / "power"
    return out, reproduce("power", tiny(), 0, out, "cpu", preset="tiny", show_progress=False)


@pytest.mark.slow
def test_the_test_stage_is_a_ledger_line_and_the_report_ships_its_policies(power_run, tmp_path):
    out, results = power_run
    lines = ledger.read(out / "test-ledger.jsonl")
    assert len(lines) == 1  # one scoring of the test set, recorded before it ran
    line = lines[0]
    test_stage = pipeline.plan(results_config(results), "power", 0, out)["test"]
    assert line["key"] == test_stage.key and line["purpose"] == "test" and line["seed"] == 1
    assert set(line["methods"]) == set(results["test"]["methods"])
    assert results["test"]["ledger"] == line
    for name, entry in results["policies"].items():
        stage = out / "stages" / entry["stage"]
        assert file_sha256(out / entry["folder"] / "model.pt") == file_sha256(stage / "model.pt") \
            == entry["model_sha256"], name
    # rescoring from the shipped policies alone gives every number again, bit for bit
    report = tmp_path / "report"
    shutil.copytree(out, report, ignore=shutil.ignore_patterns("stages", "chains"))
    rescored = rescore(report, report, "cpu", report / "ledger.jsonl", "hodt rescore (test)")
    assert rescored["agreement"]["test"]["bit_identical"] == rescored["agreement"]["test"]["compared"] > 0
    assert rescored["agreement"]["held_out"]["bit_identical"] == rescored["agreement"]["held_out"]["compared"]
    assert rescored["agreement"]["common"]["bit_identical"] == rescored["agreement"]["common"]["compared"]
    assert [c["test"] for c in rescored["claims"]] == [c["test"] for c in results["claims"]]
    assert len(ledger.read(report / "ledger.jsonl")) == 1


def results_config(results):
    return configuration.from_dict(configuration.Config, results["config"])


@pytest.mark.slow
def test_every_artifact_and_the_results_shape(power_run):
    out, results = power_run
    for name in (
        "report.md",
        "results.json",
        "figures/delay_ccdf.png",
        "figures/offline_expert.png",
        "figures/offline_medium.png",
        "figures/online_expert.png",
        "figures/online_medium.png",
    ):
        assert (out / name).is_file(), name
    saved = json.loads((out / "results.json").read_text())
    assert saved["algorithm"] == "hodt"
    assert saved["protocol"]["test"] == {"purpose": "test", "seed": 1, "episodes": 4}
    assert saved["protocol"]["development"]["episodes"] == 3
    assert set(saved["online_episodes"]) == {"expert", "medium"} and saved["online_episodes"]["medium"] > 0
    # the test set: its own episodes (not the held-out ones), every claim judged on them
    test, held_out = saved["test"]["methods"], saved["held_out"]["methods"]
    assert len(test["full_power"]["episodes"]) == 4
    assert test["full_power"]["episodes"][:3] != held_out["full_power"]["episodes"]
    for claim in saved["claims"]:
        assert claim["common"] == {"value": claim["ours"], "holds": claim["holds"]}
        assert set(claim["test"]) == {"geometric", "ci95", "mean_ratio", "median", "holds", "robust",
                                      "primary", "episodes"}
    assert "Claims on the sealed test set" in (out / "report.md").read_text()
    assert saved == json.loads(json.dumps(results))
    assert list(saved["methods"]) == [
        "full_power",
        "random_power",
        "itlinq",
        "itlinq_own_snr",
        "delayed_itlinq",
        "wmmse",
        "delayed_wmmse",
        "dt_pretrained_expert",
        "dt_finetuned_expert",
        "dt_pretrained_medium",
        "dt_finetuned_medium",
    ]
    for name, stats in saved["methods"].items():
        assert set(stats) == {"mean_ms", "p90_ms", "p99_ms", "delivered_mean_ms", "delivered", "undelivered",
                              "information"}
        assert isinstance(stats["undelivered"], int)
        assert stats["information"] == SCENARIOS["power"].information.get(name, "local")
    assert saved["methods"]["delayed_itlinq"]["information"] == "delayed"
    assert saved["methods"]["itlinq"]["information"] == "genie"
    assert [c["text"] for c in saved["claims"]] == [c.text for c in SCENARIOS["power"].claims]
    assert set(saved["wall_seconds"]) == {*STAGES, "evaluate"} and saved["cached_stages"] == []
    report = (out / "report.md").read_text()
    assert "DT fine-tuned (Medium)" in report and "figures/delay_ccdf.png" in report
    kernels = torch.backends.cpu.get_cpu_capability()
    assert f"{torch.get_num_threads()} torch thread(s) on {kernels} CPU kernels in the medium chain" in report
    for quality, kept in saved["finetuned_policies"].items():
        summary = json.loads(next((out / "stages").glob(f"finetune-{quality}-*/summary.json")).read_text())
        assert kept["model"] == "selected"
        assert kept["policy_iteration"] == summary["selected"]["policy_iteration"]
        scored = saved["methods"][f"dt_finetuned_{quality}"]["mean_ms"]
        assert scored == pytest.approx(summary["final"]["mean_ms"])
        assert f"after {kept['policy_iteration']} of 3 iterations" in report


@pytest.mark.slow
def test_the_report_shows_each_pretrained_dts_imitation_at_its_last_epoch(power_run):
    out, results = power_run
    for quality in ("expert", "medium"):
        metrics = next((out / "stages").glob(f"pretrain-{quality}-*/metrics.jsonl")).read_text().splitlines()
        last = json.loads(metrics[-1])
        shown = results["imitation"][quality]
        logged = {k.removeprefix("imitation_"): v for k, v in last.items() if k.startswith("imitation_")}
        assert shown == {"teacher": "wmmse" if quality == "expert" else "delayed_wmmse", **logged}
        assert shown["queued_slots"] > 0
    report = (out / "report.md").read_text()
    assert "## Offline imitation" in report
    row = f"| medium | delayed WMMSE (Medium) | {results['imitation']['medium']['queued_slots']} |"
    assert row in report


@pytest.mark.slow
def test_held_out_rows_equal_independent_scoring_and_their_comparisons_recount(power_run, tiny):
    out, results = power_run
    held_out = results["held_out"]
    assert (held_out["seed"], held_out["episodes"]) == (100, 3)
    assert list(held_out["methods"]) == list(results["methods"])
    folder = next((out / "stages").glob("finetune-medium-*"))
    assert main(["evaluate", "--run", str(folder), "--out", str(out / "held"), "--eval-seed", "100",
                 "--episodes", "3"]) == 0
    evaluated = json.loads((out / "held" / "evaluation.json").read_text())
    alone = evaluated["methods"]["dt_finetuned_delayed_wmmse"]
    finetuned = held_out["methods"]["dt_finetuned_medium"]
    assert finetuned["mean_ms"] == pytest.approx(alone["mean_ms"], rel=1e-12)
    assert finetuned["delivered"] == alone["delivered"] and len(finetuned["episodes"]) == 3
    assert main(["baselines", "power", "--eval-seed", "100", "--episodes", "3", "--out", str(out / "held"),
                 *tiny.sets()]) == 0
    baselines = json.loads((out / "held" / "baselines.json").read_text())["methods"]
    for name in ("full_power", "wmmse", "delayed_wmmse"):
        assert held_out["methods"][name]["mean_ms"] == pytest.approx(baselines[name]["mean_ms"], rel=1e-12)
        assert held_out["methods"][name]["reference"] is None
    pretrained = held_out["methods"]["dt_pretrained_medium"]
    assert finetuned["reference"] == "dt_pretrained_medium"
    assert pretrained["reference"] == "delayed_wmmse"
    changes = [a / b - 1 for a, b in zip(finetuned["episodes"], pretrained["episodes"], strict=True)]
    assert finetuned["median_change"] == pytest.approx(sorted(changes)[1])
    assert finetuned["episodes_better"] == sum(c < 0 for c in changes)
    claim = next(c for c in results["claims"] if c["text"].startswith("fine-tuned (Medium) below"))
    assert claim["held_out"] == pytest.approx(finetuned["mean_ms"] / pretrained["mean_ms"] - 1)
    assert claim["held_out_holds"] == (claim["held_out"] <= 0)
    report = (out / "report.md").read_text()
    assert "## Held-out episodes" in report and "evaluation seed 100" in report


@pytest.mark.slow
def test_no_held_out_episodes_no_section(power_run, tiny):
    out, first = power_run  # every other stage is cached
    results = reproduce("power", tiny(**{"reproduce.held_out_episodes": 0}), 0, out, "cpu",
                        preset="tiny", show_progress=False)
    assert "held_out" not in results and "held-out" not in results["wall_seconds"]
    assert "held_out" not in results["claims"][0] and results["methods"] == first["methods"]
    assert "Held-out episodes" not in (out / "report.md").read_text()


@pytest.mark.slow
def test_a_medium_only_reproduction_reuses_the_medium_chain_and_judges_only_its_claims(power_run, tmp_path,
                                                                                      tiny):
    out, full = power_run
    for stage in ("baselines", "collect-medium", "pretrain-medium", "finetune-medium"):
        (folder,) = (out / "stages").glob(f"{stage}-*")
        shutil.copytree(folder, tmp_path / "stages" / folder.name)
    medium = reproduce("power", tiny(**{"reproduce.chains": "medium"}), 0, tmp_path, "cpu", preset="tiny",
                       show_progress=False)
    assert medium["chains"] == ["medium"]
    assert medium["cached_stages"] == ["baselines", "collect-medium", "pretrain-medium", "finetune-medium"]
    baselines = list(full["methods"])[:7]
    assert list(medium["methods"]) == [*baselines, "dt_pretrained_medium", "dt_finetuned_medium"]
    for name, row in medium["methods"].items():
        assert row == full["methods"][name], name
    texts = [c["text"] for c in medium["claims"]]
    assert texts == [c.text for c in SCENARIOS["power"].claims if "xpert" not in c.text]
    worst, = [c for c in medium["claims"] if "delayed ITLinQ" in c["text"]]  # every DT: the medium ones here
    means = {name: row["mean_ms"] for name, row in medium["methods"].items()}
    best_baseline = min(means["full_power"], means["delayed_itlinq"], means["random_power"])
    assert worst["ours"] == pytest.approx(max(means["dt_pretrained_medium"], means["dt_finetuned_medium"])
                                          / best_baseline - 1)
    assert set(medium["online_episodes"]) == {"medium"} and len(medium["test"]["methods"]) == 9
    report = (tmp_path / "report.md").read_text()
    assert "Expert)" not in report.replace("ideal WMMSE (Expert)", "")
    assert not (tmp_path / "figures" / "online_expert.png").exists()
    with pytest.raises(UserError, match="--only must be one of medium"):
        reproduce("power", tiny(**{"reproduce.chains": "medium"}), 0, tmp_path, "cpu", only="expert")


@pytest.mark.slow
def test_dt_rows_equal_hodt_evaluate_on_the_stage_runs(power_run, capsys):
    out, results = power_run
    folder = next((out / "stages").glob("finetune-medium-*"))
    assert main(["evaluate", "--run", str(folder), "--out", str(out / "check")]) == 0
    row = json.loads((out / "check" / "evaluation.json").read_text())["methods"]["dt_finetuned_delayed_wmmse"]
    assert row["mean_ms"] == pytest.approx(results["methods"]["dt_finetuned_medium"]["mean_ms"], rel=1e-12)


@pytest.mark.slow
def test_a_second_run_skips_every_stage_and_a_change_reruns_only_downstream(power_run, tiny):
    out, first = power_run
    again = reproduce("power", tiny(), 0, out, "cpu", preset="tiny", show_progress=False)
    assert again["cached_stages"] == STAGES
    assert again["methods"] == first["methods"]
    changed = reproduce(
        "power", tiny(**{"finetune.lambda_rl": 0.5}), 0, out, "cpu", preset="tiny", show_progress=False
    )
    assert changed["cached_stages"] == STAGES[:5]  # baselines, datasets and pretraining reused
    # the held-out episodes feed no training stage: changing them reruns only their scoring
    fewer = reproduce(
        "power", tiny(**{"reproduce.held_out_episodes": 2}), 0, out, "cpu", preset="tiny", show_progress=False
    )
    assert fewer["cached_stages"] == [*STAGES[:-2], "test"] and fewer["methods"] == first["methods"]
    assert changed["methods"]["dt_pretrained_medium"] == first["methods"]["dt_pretrained_medium"]


@pytest.mark.slow
def test_resume_after_a_kill_between_stages(power_run, tmp_path, monkeypatch, tiny):
    _, uninterrupted = power_run
    real = pipeline._run_stage
    calls = []

    def killed_at_pretraining(stage, *args, **kwargs):
        calls.append(stage.name)
        if stage.name == "pretrain-medium":
            raise KeyboardInterrupt
        return real(stage, *args, **kwargs)

    monkeypatch.setattr(pipeline, "_run_stage", killed_at_pretraining)
    with pytest.raises(KeyboardInterrupt):
        reproduce("power", tiny(), 0, tmp_path, "cpu", preset="tiny", show_progress=False)
    monkeypatch.setattr(pipeline, "_run_stage", real)
    resumed = reproduce("power", tiny(), 0, tmp_path, "cpu", preset="tiny", show_progress=False)
    assert resumed["cached_stages"] == STAGES[:4]
    assert resumed["methods"] == uninterrupted["methods"]


@pytest.mark.slow
def test_a_resumed_training_stage_is_timed_by_its_own_clock_over_every_invocation(power_run, tmp_path, tiny):
    out, _ = power_run
    chain = tmp_path / "chain"
    reproduce("power", tiny(), 0, chain, "cpu", preset="tiny", show_progress=False, only="medium")
    folder = next((chain / "stages").glob("finetune-medium-*"))
    (folder / "stage.json").unlink()  # as if killed after its last checkpoint
    clock = json.loads((folder / "metrics.jsonl").read_text().splitlines()[-1])["wall_seconds"]
    resumed = reproduce("power", tiny(), 0, chain, "cpu", preset="tiny", show_progress=False, only="medium")
    assert resumed["resumed_stages"] == ["finetune-medium"]
    assert resumed["wall_seconds"]["finetune-medium"] == clock
    report = reproduce("power", tiny(), 0, chain, "cpu", preset="tiny", show_progress=False)
    assert report["resumed_stages"] == ["finetune-medium"]
    assert f"| finetune-medium | {clock:.0f} | cached, resumed |" in (chain / "report.md").read_text()
    fresh = json.loads((out / "results.json").read_text())
    assert fresh["resumed_stages"] == [] and "| resumed |" not in (out / "report.md").read_text()


@pytest.mark.slow
def test_chains_run_apart_then_a_last_call_writes_the_same_report(power_run, tmp_path, tiny):
    _, whole = power_run
    for quality in ("medium", "expert"):  # as two processes would, in either order
        chain = reproduce(
            "power", tiny(), 0, tmp_path, "cpu", preset="tiny", show_progress=False, only=quality
        )
        stages = [f"{step}-{quality}" for step in ("collect", "pretrain", "finetune")]
        assert list(chain["wall_seconds"]) == stages
    assert not (tmp_path / "report.md").exists()
    final = reproduce("power", tiny(), 0, tmp_path, "cpu", preset="tiny", show_progress=False)
    assert final["cached_stages"] == STAGES[1:-2]  # the chains leave the baselines and the scoring
    assert final["methods"] == whole["methods"]


@pytest.mark.slow
def test_parallel_chains_give_the_same_report(power_run, tmp_path, tiny):
    _, whole = power_run  # one process; the chains run in two, one thread each (as the tests do)
    parallel = reproduce("power", tiny(), 0, tmp_path, "cpu", preset="tiny", show_progress=False,
                         parallel=True)
    assert parallel["methods"] == whole["methods"] and parallel["claims"] == whole["claims"]
    assert parallel["cached_stages"] == [] and set(parallel["wall_seconds"]) == set(whole["wall_seconds"])
    assert (tmp_path / "chains" / "expert.log").is_file() and (tmp_path / "chains" / "medium.log").is_file()


@pytest.mark.slow
def test_beam_reproduction_and_cli(tmp_path, capsys, tiny):
    sets = tiny.sets()
    assert main(["reproduce", "beam", "--out", str(tmp_path), *sets]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert list(results["methods"])[:4] == ["random", "max_gain", "coordinate_descent", "exhaustive"]
    assert (tmp_path / "figures" / "delay_cdf.png").is_file()
    out = capsys.readouterr().out
    assert "fine-tuning improves the medium policy" in out and ("[yes]" in out or "[no ]" in out)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["reproduce", "power", "--preset", "nope"], "preset"),
        (["reproduce", "power", "--train-seed", "-1"], "--train-seed"),
        (["reproduce", "power", "--set", "reproduce.expert_policy=max_gain"], "reproduce.expert_policy"),
        (["sweep", "power", "--seeds", "0"], "--seeds"),
        (["reproduce", "power", "--only", "novice"], "--only"),
        (["reproduce", "power", "--set", "reproduce.held_out_seed=4"], "reproduce.held_out_seed"),
    ],
)
def test_bad_inputs_exit_2(args, needle, tmp_path, capsys):
    assert main([*args, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err


def test_claims_on_the_papers_own_table_hold():
    for scenario, spec in SCENARIOS.items():
        methods = {name: {"mean_ms": row[0]} for name, row in spec.paper_table.items()}
        methods.setdefault("random_power", {"mean_ms": 468.2})
        assert all(claim["holds"] for claim in check_claims(scenario, methods)), scenario


def test_interval_is_the_student_t_half_width():
    stats = interval([1.0, 2.0, 3.0])
    assert stats["mean"] == 2.0 and stats["half_width"] == pytest.approx(4.302653 * 1.0 / 3**0.5, rel=1e-6)
    assert interval([None, None])["mean"] is None


@pytest.mark.slow
def test_a_reproduction_links_the_finished_stages_of_another_of_the_same_keys(power_run, tmp_path, tiny):
    out, _ = power_run
    config = tiny(**{"finetune.lambda_rl": 0.0})  # another fine-tuning of the same datasets and pretraining
    other = tmp_path / "other"
    results = reproduce("power", config, 0, other, "cpu", preset="tiny", show_progress=False, reuse=out)
    lent = ["baselines", "collect-expert", "collect-medium", "pretrain-expert", "pretrain-medium"]
    assert results["reused_stages"] == {"from": str(out), "stages": lent}
    assert set(lent) <= set(results["cached_stages"]) and "finetune-medium" not in results["cached_stages"]
    mine, theirs = (pipeline.plan(pipeline.seeded(c, 0), "power", 0, root) for c, root in ((config, other),
                                                                                          (tiny(), out)))
    for name in lent:
        for path in theirs[name].folder.iterdir():
            assert file_sha256(mine[name].folder / path.name) == file_sha256(path), (name, path.name)
    assert mine["finetune-medium"].key != theirs["finetune-medium"].key


def test_a_sweep_reports_each_unfinished_seeds_last_progress_line(tmp_path):
    from hodt.reproduce.sweep import _status, progress_log

    log = progress_log(tmp_path / "seed_0")
    log.parent.mkdir()
    log.write_text("pretrain-expert 1/20\nepochs  2/20  delay 41.0 ms  0:01:10\n")
    assert _status(tmp_path, [0, 3]) == "seed 0: epochs  2/20  delay 41.0 ms  0:01:10; seed 3: queued"


@pytest.mark.slow
def test_sweep_on_a_local_ray(tmp_path, tiny):
    pytest.importorskip("ray")
    from hodt.reproduce.sweep import sweep

    try:
        summary = sweep("power", 2, "quick", tiny.overrides, tmp_path, "cpu")
    except UserError as error:  # a sandbox that cannot host Ray's local processes
        if "cannot start or reach Ray" not in str(error):
            raise
        pytest.skip(str(error))
    assert summary["seeds"] == 2 and (tmp_path / "sweep.md").is_file()
    assert {"seed_0", "seed_1"} <= {p.name for p in tmp_path.iterdir()}
    # each seed's progress went to its log, line by line, for the driver to report
    assert all("fine-tune" in (tmp_path / f"seed_{s}" / "progress.log").read_text() for s in (0, 1))
    mean = summary["methods"]["dt_finetuned_medium"]["mean_ms"]
    assert mean["n"] == 2 and mean["half_width"] is not None
    seeds = [json.loads((tmp_path / f"seed_{s}" / "results.json").read_text()) for s in (0, 1)]
    # the baselines share the evaluation episode: no spread over training seeds
    assert summary["methods"]["wmmse"]["mean_ms"]["half_width"] == pytest.approx(0.0, abs=1e-9)
    assert aggregate("power", "quick", [0, 1], seeds) == summary
    report = (tmp_path / "sweep.md").read_text()
    assert "±" in report and "## The sealed test set (4 episodes" in report
    assert summary["online_episodes"] == [s["online_episodes"] for s in seeds]
    on_test = summary["test_methods"]["dt_finetuned_medium"]["mean_ms"]
    assert on_test["mean"] == pytest.approx(
        sum(s["test"]["methods"]["dt_finetuned_medium"]["mean_ms"] for s in seeds) / 2)
    judged = [c for c in summary["claims"] if "over_seeds" in c]
    assert judged and all(len(c["over_seeds"]["per_seed"]) == 2 for c in judged)
    first = judged[0]["over_seeds"]["per_seed"][0]["geometric"]
    assert f"{100 * first:+.1f}%" in report
    # a second sweep into the same folder reads the finished seeds: nothing trains, no test set is
    # scored again; a folder of another configuration is refused
    from hodt.evaluate.ledger import default_ledger

    scored = default_ledger(tmp_path).read_text()
    assert sweep("power", 2, "quick", tiny.overrides, tmp_path, "cpu") == summary
    assert default_ledger(tmp_path).read_text() == scored
    with pytest.raises(UserError, match="another configuration"):
        sweep("power", 2, "quick", {**tiny.overrides, "finetune.lambda_kl": 0.5}, tmp_path, "cpu")
