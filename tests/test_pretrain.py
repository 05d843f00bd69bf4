"""Offline pretraining end to end: run folder, exact resume, CLI errors, ``hodt evaluate``."""

from __future__ import annotations

import json

import pytest
import torch

import hodt.train.pretrain as pretrain_module
from hodt.cli import main
from hodt.data.dataset import collect, save
from hodt.errors import UserError
from hodt.evaluate.scoring import evaluate_model
from hodt.models.decision_transformer import DecisionTransformer
from hodt.models.io import load_policy
from hodt.scenarios import SCENARIOS
from hodt.train.pretrain import pretrain

SLOTS = 24  # the tiny config's episode length (tests/conftest.py)
RUN_FILES = (
    "config.json", "metrics.jsonl", "checkpoint.pt", "model.pt", "learning_curve.png", "summary.json",
)


@pytest.fixture(scope="module")
def tiny_config(tiny_config):
    """Three epochs, so that a run killed after the second still has one to go."""
    return tiny_config.but(**{"pretrain.epochs": 3})


@pytest.fixture(scope="module")
def datasets(tmp_path_factory, tiny_config):
    folder = tmp_path_factory.mktemp("datasets")
    config = tiny_config()
    paths = {}
    for scenario, policy in (("power", "itlinq"), ("beam", "max_gain")):
        paths[scenario] = folder / f"{scenario}.h5"
        save(collect(config, SCENARIOS[scenario], policy, 2, 0, "cpu"), paths[scenario])
    return paths


@pytest.fixture(scope="module")
def finished_run(datasets, tmp_path_factory, tiny_config):
    """Run A: three epochs, uninterrupted."""
    run = tmp_path_factory.mktemp("runs") / "a"
    summary = pretrain(tiny_config(), datasets["power"], run, "cpu")
    return run, summary


def metrics_of(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def without_wall_clock(rows):
    return [{k: v for k, v in row.items() if k != "wall_seconds"} for row in rows]


def test_run_folder(finished_run):
    run, summary = finished_run
    for name in RUN_FILES:
        assert (run / name).is_file(), name
    assert not list(run.glob("*.tmp*"))
    rows = metrics_of(run)
    assert [row["epoch"] for row in rows] == [1, 2, 3]
    for row in rows:
        for key in ("loss", "eval_return", "eval_mean_delay_ms", "wall_seconds"):
            assert key in row, key
        assert row["loss"] > 0 and row["eval_return"] <= 0 and row["wall_seconds"] > 0
    assert [row["step"] for row in rows] == [3, 6, 9]
    assert rows[0]["wall_seconds"] <= rows[1]["wall_seconds"] <= rows[2]["wall_seconds"]
    saved = json.loads((run / "config.json").read_text())
    assert saved["config"]["model"]["d_model"] == 16 and saved["config"]["pretrain"]["epochs"] == 3
    assert saved["dataset_scenario"] == "power" and saved["dataset_shape"] == [2, SLOTS, 7]
    on_disk = json.loads((run / "summary.json").read_text())
    assert on_disk == summary
    assert summary["scenario"] == "power" and summary["dataset_policy"] == "itlinq"
    assert summary["final"] == rows[-1] and summary["epochs"] == 3
    assert summary["target_return"] >= summary["dataset_average_return"]
    assert (run / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_checkpoints_load_with_weights_only(finished_run):
    run, _ = finished_run
    state = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert {"model", "optimizer", "scheduler", "sampler_rng", "torch_rng", "epoch"} <= set(state)
    assert state["epoch"] == 3
    policy = torch.load(run / "model.pt", map_location="cpu", weights_only=True)
    assert torch.equal(policy["state_dict"]["head.weight"], state["model"]["head.weight"])
    model, meta = load_policy(run / "model.pt")
    assert isinstance(model, DecisionTransformer) and not model.training
    assert meta["scenario"] == "power" and meta["model_config"]["context"] == 4
    # the scaler's statistics travel with the model
    assert not torch.equal(model.scaler.own_scale, torch.ones_like(model.scaler.own_scale))


def test_evaluation_cached_equals_full_recompute(finished_run, tiny_config):
    run, summary = finished_run
    model, meta = load_policy(run / "model.pt")
    config = played_config(run, tiny_config)
    cached = evaluate_model(model, config, "power", meta["target_return"], "cpu", use_cache=True)
    full = evaluate_model(model, config, "power", meta["target_return"], "cpu", use_cache=False)
    assert cached == full
    assert cached["return"] == pytest.approx(summary["final"]["eval_return"])


def interrupted_in_epoch_2(config, dataset, run) -> None:
    """A run of ``config`` that the user stops with ^C during epoch 2's evaluation."""
    real, calls = pretrain_module.evaluate_model, []

    def crash_on_second_call(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    with pytest.MonkeyPatch.context() as patch, pytest.raises(KeyboardInterrupt):
        patch.setattr(pretrain_module, "evaluate_model", crash_on_second_call)
        pretrain(config, dataset, run, "cpu")


def played_config(run, tiny_config):
    """The config a run's model is played with: the tiny one, with the run dataset's scenario."""
    dataset = pretrain_module.load_dataset(json.loads((run / "config.json").read_text())["dataset"])
    return pretrain_module.scenario_config(dataset, tiny_config())


def test_resume_after_interruption_is_exact(datasets, finished_run, tmp_path, tiny_config):
    run_a, _ = finished_run
    run_b = tmp_path / "b"
    interrupted_in_epoch_2(tiny_config(), datasets["power"], run_b)
    assert [row["epoch"] for row in metrics_of(run_b)] == [1]
    assert torch.load(run_b / "checkpoint.pt", weights_only=True)["epoch"] == 1
    assert not (run_b / "model.pt").exists() and not (run_b / "summary.json").exists()

    pretrain(tiny_config(), datasets["power"], run_b, "cpu", resume=True)
    a = torch.load(run_a / "model.pt", weights_only=True)["state_dict"]
    b = torch.load(run_b / "model.pt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name
    assert without_wall_clock(metrics_of(run_a)) == without_wall_clock(metrics_of(run_b))
    ca = torch.load(run_a / "checkpoint.pt", weights_only=True)
    cb = torch.load(run_b / "checkpoint.pt", weights_only=True)
    assert torch.equal(ca["sampler_rng"], cb["sampler_rng"]) and torch.equal(ca["torch_rng"], cb["torch_rng"])
    assert ca["scheduler"] == cb["scheduler"]


def test_resume_of_a_finished_run_changes_nothing(datasets, finished_run, tiny_config):
    run, summary = finished_run
    before = metrics_of(run)
    weights = torch.load(run / "model.pt", weights_only=True)["state_dict"]
    again = pretrain(tiny_config(), datasets["power"], run, "cpu", resume=True)
    assert without_wall_clock(metrics_of(run)) == without_wall_clock(before)
    assert again["final"] == summary["final"]
    after = torch.load(run / "model.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(weights[name], after[name]) for name in weights)


def test_resume_with_another_config_is_refused(datasets, finished_run, tiny_config):
    run, _ = finished_run
    with pytest.raises(UserError, match="different config"):
        pretrain(tiny_config(**{"pretrain.learning_rate": 1e-3}), datasets["power"], run, "cpu", resume=True)


def test_resume_ignores_settings_of_later_stages(datasets, finished_run, tiny_config):
    run, summary = finished_run
    again = pretrain(tiny_config(**{"finetune.lambda_rl": 0.5}), datasets["power"], run, "cpu", resume=True)
    assert again["final"] == summary["final"]




def test_beam_pretraining(datasets, tmp_path, tiny_config):
    run = tmp_path / "beam"
    summary = pretrain(tiny_config(**{"pretrain.epochs": 1}), datasets["beam"], run, "cpu")
    assert summary["scenario"] == "beam" and summary["dataset_policy"] == "max_gain"
    for name in RUN_FILES:
        assert (run / name).is_file(), name
    model, _ = load_policy(run / "model.pt")
    assert model.config.num_actions == 9 and model.config.max_slots == SLOTS


# --- the commands ---------------------------------------------------------------------------------------


def one_error_line(capsys, needle):
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("hodt: error: ") and needle in lines[0], lines[0]
    assert "Traceback" not in captured.err


def test_cli_resume_without_checkpoint_exits_2(datasets, tmp_path, capsys, tiny_config):
    run = tmp_path / "fresh"
    code = main(["pretrain", "--dataset", str(datasets["power"]), "--out", str(run), "--resume",
                 "--preset", "quick", *tiny_config.sets()])
    assert code == 2
    one_error_line(capsys, "--resume")
    assert not run.exists()


def test_cli_second_run_into_a_used_folder_exits_2(datasets, finished_run, capsys, tiny_config):
    run, _ = finished_run
    before = {name: (run / name).read_bytes() for name in ("metrics.jsonl", "model.pt", "summary.json")}
    code = main(["pretrain", "--dataset", str(datasets["power"]), "--out", str(run), "--preset", "quick",
                 *tiny_config.sets()])
    assert code == 2
    one_error_line(capsys, "--resume")
    assert {name: (run / name).read_bytes() for name in before} == before


def test_cli_missing_dataset_exits_2(tmp_path, capsys, tiny_config):
    code = main(["pretrain", "--dataset", str(tmp_path / "nope.h5"), "--out", str(tmp_path / "r"), "--preset",
                 "quick", *tiny_config.sets()])
    assert code == 2
    one_error_line(capsys, "nope.h5")
    assert not (tmp_path / "r").exists()


def test_cli_pretrain_then_evaluate(datasets, tmp_path, capsys, tiny_config):
    run = tmp_path / "cli"
    code = main(["pretrain", "--dataset", str(datasets["power"]), "--out", str(run), "--preset", "quick",
                 *tiny_config.sets(), "--set", "pretrain.epochs=1"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    for name in RUN_FILES:
        assert (run / name).is_file(), name
    code = main(["evaluate", "--run", str(run)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    report = json.loads((run / "evaluation.json").read_text())
    assert report["scenario"] == "power" and report["slots"] == SLOTS
    assert report["seed"] == 4 and report["episodes"] == 1
    assert len(report["methods"]) == 1
    (name, stats), = report["methods"].items()
    assert name.startswith("dt_") and "itlinq" in name
    for key in ("mean_ms", "p90_ms", "p99_ms", "delivered", "undelivered"):
        assert key in stats, key
    assert isinstance(stats["delivered"], int) and stats["delivered"] > 0
    assert 0 < stats["mean_ms"] and stats["p90_ms"] <= stats["p99_ms"]
    # the same numbers as the last evaluation of training (same episode, same greedy policy)
    final = json.loads((run / "summary.json").read_text())["final"]
    assert stats["mean_ms"] == pytest.approx(final["eval_mean_delay_ms"])
    assert report["return"] == pytest.approx(final["eval_return"])
    # another seed and --out elsewhere
    out = tmp_path / "elsewhere"
    assert main(["evaluate", "--run", str(run), "--eval-seed", "7", "--out", str(out)]) == 0
    other = json.loads((out / "evaluation.json").read_text())
    assert other["seed"] == 7
    capsys.readouterr()


def test_cli_evaluate_without_a_run_exits_2(tmp_path, capsys):
    code = main(["evaluate", "--run", str(tmp_path / "nothing")])
    assert code == 2
    one_error_line(capsys, "model.pt")


# --- known bugs ------------------------------------------------------------------------------------------


def test_cli_pretrain_when_nothing_is_delivered(tmp_path, capsys, tiny_config):
    config = tiny_config(**{"power.traffic.packet_bits": 1e9, "power.traffic.slots": 8})
    path = tmp_path / "heavy.h5"
    save(collect(config, SCENARIOS["power"], "full_power", 1, 0, "cpu"), path)
    run = tmp_path / "run"
    code = main(["pretrain", "--dataset", str(path), "--out", str(run), "--preset", "quick",
                 *tiny_config.sets(), "--set", "pretrain.epochs=1"])
    capsys.readouterr()
    assert code == 0
    # nothing is delivered, yet every packet counts: at its age when the episode ends
    delay = json.loads((run / "summary.json").read_text())["final"]["eval_mean_delay_ms"]
    assert 0 < delay <= 8 * 20.0


def test_resume_with_another_dataset_is_refused(datasets, tmp_path, tiny_config):
    run = tmp_path / "run"
    pretrain(tiny_config(**{"pretrain.epochs": 1}), datasets["power"], run, "cpu")
    other = tmp_path / "other.h5"
    save(collect(tiny_config(), SCENARIOS["power"], "full_power", 2, 9, "cpu"), other)
    with pytest.raises(UserError, match="dataset"):
        pretrain(tiny_config(**{"pretrain.epochs": 1}), other, run, "cpu", resume=True)


@pytest.mark.parametrize("damage", ["x\n", "{}\n"])
def test_a_resume_over_a_damaged_config_json_is_one_line(datasets, tmp_path, capsys, tiny_config, damage):
    run = tmp_path / "run"
    pretrain(tiny_config(**{"pretrain.epochs": 1}), datasets["power"], run, "cpu")
    (run / "config.json").write_text(damage)
    capsys.readouterr()
    code = main(["pretrain", "--dataset", str(datasets["power"]), "--out", str(run), "--resume",
                 *tiny_config.sets(**{"pretrain.epochs": 1})])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "config.json" in err[0] and "damaged" in err[0], err
    assert (run / "config.json").read_text() == damage


@pytest.mark.parametrize("damage", ["x\n", '{"epoch": "one", "wall_seconds": 1}\n', "[1]\n"])
def test_a_resume_over_damaged_metrics_is_one_line_and_writes_nothing(datasets, tmp_path, capsys,
                                                                      tiny_config, damage):
    run = tmp_path / "run"
    pretrain(tiny_config(**{"pretrain.epochs": 1}), datasets["power"], run, "cpu")
    (run / "metrics.jsonl").write_text(damage)
    before = {path.name: path.stat().st_mtime_ns for path in run.iterdir()}
    capsys.readouterr()
    code = main(["pretrain", "--dataset", str(datasets["power"]), "--out", str(run), "--resume",
                 *tiny_config.sets(**{"pretrain.epochs": 1})])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "metrics.jsonl line 1" in err[0] and "damaged" in err[0], err
    assert {path.name: path.stat().st_mtime_ns for path in run.iterdir()} == before
