"""Every failure a user can cause ends in one line and loses nothing.

A table of bad inputs, each run through ``hodt.cli.main``: exit code 2, exactly one line on stderr
starting with ``hodt: error:``, no traceback, and nothing written (no ``*.tmp``, no new file or
folder). Then the failures that need a process of their own: a full disk during ``collect``,
``pretrain`` and ``finetune`` (the last good checkpoint loads and ``--resume`` continues), and Ctrl-C.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
import torch

from hodt import checkpoint
from hodt.cli import main

COLLECT = ["--slots", "24", "--set", "power.rings=1"]


@pytest.fixture(scope="module")
def world(tmp_path_factory, tiny_config):
    """A folder holding every kind of thing a bad input points at."""
    root = tmp_path_factory.mktemp("world")
    (root / "file").write_text("not a folder\n")
    (root / "folder").mkdir()
    (root / "junk.h5").write_text("not HDF5\n")
    dataset = root / "d.h5"
    assert main(["collect", "power", "--policy", "itlinq", "--episodes", "2", "--out", str(dataset),
                 *COLLECT]) == 0
    for name, edit in (("old.h5", {"schema_version": 1}), ("edited.h5", {"policy": "wmmse"})):
        shutil.copy(dataset, root / name)
        with h5py.File(root / name, "r+") as f:
            f.attrs.update(edit)
    run = root / "run"
    sets = tiny_config.sets(**{"pretrain.epochs": 1, "pretrain.steps_per_epoch": 2})
    assert main(["pretrain", "--dataset", str(dataset), "--out", str(run), *sets]) == 0
    mixed = root / "mixed"
    shutil.copytree(run, mixed)
    identity = json.loads((mixed / "config.json").read_text())
    identity["dataset_scenario"] = "beam"
    (mixed / "config.json").write_text(json.dumps(identity))
    uncapped = root / "uncapped"  # saved before hodt recorded the data's largest return-to-go
    shutil.copytree(run, uncapped)
    state = checkpoint.load(uncapped / "model.pt")
    del state["state_dict"]["scaler.return_ceiling"]
    checkpoint.save(state, uncapped / "model.pt")
    unfinished = root / "unfinished"  # a pretraining run still at work: model.pt comes at its end
    shutil.copytree(run, unfinished)
    (unfinished / "model.pt").unlink()
    (unfinished / "summary.json").unlink()
    results = root / "results"
    results.mkdir()
    (results / "baselines.json").write_text("{}\n")
    return root


def _fill(template: list[str], root: Path) -> list[str]:
    return [word.replace("{w}", str(root)) for word in template]


# (argv with {w} for the world folder, a word the one line must contain)
BAD_INPUTS = [
    # output places, checked before any work
    (["baselines", "power", "--out", "{w}/file"], "is a file, not a folder"),
    (["baselines", "power", "--out", "{w}/file/sub"], "which is a file"),
    (["baselines", "power", "--out", "/sys/hodt-out"], "cannot write in /sys"),
    (["baselines", "power", "--out", "{w}/results"], "--force"),
    (["collect", "power", "--policy", "itlinq", "--episodes", "1", "--out", "{w}/folder", *COLLECT],
     "is a folder, not a file"),
    (["collect", "power", "--policy", "itlinq", "--episodes", "1", "--out", "{w}/file/d.h5", *COLLECT],
     "which is a file"),
    (["collect", "power", "--policy", "itlinq", "--episodes", "1", "--out", "/sys/d.h5", *COLLECT],
     "cannot write in /sys"),
    (["collect", "power", "--policy", "itlinq", "--episodes", "1", "--out", "{w}/d.h5", *COLLECT], "--force"),
    (["pretrain", "--dataset", "{w}/d.h5", "--out", "{w}/file"], "is a file, not a folder"),
    (["pretrain", "--dataset", "{w}/d.h5", "--out", "{w}/file/run"], "which is a file"),
    (["pretrain", "--dataset", "{w}/d.h5", "--out", "/sys/run"], "cannot write in /sys"),
    (["finetune", "--from", "{w}/run", "--out", "{w}/file"], "is a file, not a folder"),
    (["finetune", "--scratch", "power", "--out", "/sys/run"], "cannot write in /sys"),
    (["evaluate", "--run", "{w}/run", "--out", "{w}/file"], "is a file, not a folder"),
    (["evaluate", "--run", "{w}/run", "--out", "{w}/file/x"], "which is a file"),
    (["reproduce", "power", "--out", "{w}/file"], "is a file, not a folder"),
    (["reproduce", "power", "--out", "{w}/file/x"], "which is a file"),
    pytest.param(["sweep", "power", "--out", "{w}/file"], "is a file, not a folder",
                 marks=pytest.mark.slow),  # imports Ray's side of hodt
    # sizes against the machine
    (["collect", "power", "--policy", "itlinq", "--episodes", "100000000", "--out", "{w}/big.h5", *COLLECT],
     "of memory"),
    (["baselines", "power", "--episodes", "100000000", "--out", "{w}/big"], "of memory"),
    (["collect", "power", "--policy", "itlinq", "--episodes", "1", "--out", "{w}/big.h5", "--slots",
      "1000000000", "--set", "power.rings=1"], "lower power.traffic.slots"),
    (["baselines", "power", "--set", "power.traffic.slots=1000000000", "--out", "{w}/big"],
     "lower power.traffic.slots"),
    # inputs that are not what they claim to be
    (["pretrain", "--dataset", "{w}/folder", "--out", "{w}/r"], "is a directory"),
    (["pretrain", "--dataset", "{w}/nope.h5", "--out", "{w}/r"], "does not exist"),
    (["pretrain", "--dataset", "{w}/junk.h5", "--out", "{w}/r"], "not a readable"),
    (["pretrain", "--dataset", "{w}/old.h5", "--out", "{w}/r"], "re-run hodt collect"),
    (["pretrain", "--dataset", "{w}/edited.h5", "--out", "{w}/r"], "checksum"),
    (["pretrain", "--dataset", "{w}/d.h5", "--out", "{w}/run"], "already holds a run"),
    (["finetune", "--from", "{w}/file", "--out", "{w}/r"], "is a file"),
    (["finetune", "--from", "{w}/folder", "--out", "{w}/r"], "no model.pt"),
    (["finetune", "--from", "{w}/run", "--dataset", "{w}/folder", "--out", "{w}/r"], "is a directory"),
    (["finetune", "--scratch", "radar", "--out", "{w}/r"], "radar"),
    (["finetune", "--out", "{w}/r"], "exactly one"),
    (["finetune", "--scratch", "power", "--dataset", "{w}/d.h5", "--out", "{w}/r"], "--scratch"),
    (["evaluate", "--run", "{w}/file"], "is a file"),
    (["evaluate", "--run", "{w}/folder"], "no model.pt"),
    (["evaluate", "--run", "{w}/mixed"], "mixes two runs"),
    (["evaluate", "--run", "{w}/unfinished"], "has not finished"),
    # sizes that do not fit, refused before a run folder is made
    (["pretrain", "--dataset", "{w}/d.h5", "--out", "{w}/r", "--set", "pretrain.batch_size=100000000"],
     "lower pretrain.batch_size"),
    (["pretrain", "--dataset", "{w}/d.h5", "--out", "{w}/r", "--set", "model.d_model=65536"],
     "lower model.d_model"),
    (["finetune", "--from", "{w}/run", "--out", "{w}/r", "--set", "finetune.batch_size=100000000"],
     "lower finetune.batch_size"),
    (["finetune", "--scratch", "power", "--out", "{w}/r", "--set", "model.d_model=65536", *COLLECT[2:],
      "--set", "power.traffic.slots=24"], "lower model.d_model"),
    # settings a trained policy cannot take: its shape, its slot embedding, what scoring does not read
    (["evaluate", "--run", "{w}/run", "--set", "power.max_neighbors=3"], "max_neighbors 6 -> 3"),
    (["evaluate", "--run", "{w}/run", "--set", "power.power_levels=4"], "num_actions 7 -> 4"),
    (["evaluate", "--run", "{w}/run", "--set", "model.d_model=128"], "d_model 16 -> 128"),
    (["evaluate", "--run", "{w}/run", "--set", "model.n_head=4"], "n_head 2 -> 4"),
    (["evaluate", "--run", "{w}/run", "--set", "model.n_layer=2"], "n_layer 1 -> 2"),
    (["evaluate", "--run", "{w}/run", "--set", "model.context=8"], "context 4 -> 8"),
    (["evaluate", "--run", "{w}/run", "--set", "model.action_head=factorized"], "is retired"),
    (["pretrain", "--dataset", "{w}/d.h5", "--out", "{w}/r", "--set", "pretrain.weight_average_decay=0.9"],
     "hodt at commit 86abdd1"),
    (["evaluate", "--run", "{w}/run", "--set", "power.traffic.slots=25"], "slot embedding"),
    (["evaluate", "--run", "{w}/run", "--set", "model.dropout=0.1"], "would change nothing"),
    (["evaluate", "--run", "{w}/run", "--set", "pretrain.seed=3"], "would change nothing"),
    (["evaluate", "--run", "{w}/run", "--set", "beam.beams=4"], "reads only the power.*"),
    (["evaluate", "--run", "{w}/run", "--set", "power.max_neighbors=-1"], "power.max_neighbors"),
    (["finetune", "--from", "{w}/run", "--out", "{w}/r", "--set", "model.d_model=32"], "d_model 16 -> 32"),
    (["finetune", "--from", "{w}/run", "--out", "{w}/r", "--set", "power.max_neighbors=4"],
     "max_neighbors 6 -> 4"),
    (["finetune", "--from", "{w}/run", "--out", "{w}/r", "--set", "power.doppler_hz=5"],
     "keeps its model, pretraining and power settings"),
    (["finetune", "--from", "{w}/run", "--out", "{w}/r", "--set", "pretrain.seed=5"], "--set pretrain.seed"),
    # flags and values
    (["baselines", "nope", "--out", "{w}/x"], "unknown scenario 'nope'"),
    (["baselines", "power", "--set", "power.bogus=1", "--out", "{w}/x"], "unknown config field power.bogus;"),
    (["baselines", "power", "--set", "power.rings", "--out", "{w}/x"], "FIELD=VALUE"),
    (["baselines", "power", "--set", "power.rings=1.5", "--out", "{w}/x"], "power.rings"),
    (["baselines", "power", "--eval-seed", "-1", "--out", "{w}/x"], "evaluation.seed"),
    (["baselines", "power", "--seed", "1", "--out", "{w}/x"], "--seed"),
    (["baselines", "power", "--preset", "huge", "--out", "{w}/x"], "huge"),
    (["baselines", "power", "--device", "tpu", "--out", "{w}/x"], "tpu"),
    (["baselines", "power", "--method", "nope", "--out", "{w}/x"], "nope"),
    (["collect", "power", "--policy", "nope", "--episodes", "1", "--out", "{w}/x.h5"], "nope"),
    (["collect", "power", "--policy", "itlinq", "--episodes", "0", "--out", "{w}/x.h5"], "--episodes"),
    (["collect", "power", "--policy", "itlinq", "--episodes", "1", "--dataset-seed", "-1", "--out",
      "{w}/x.h5"], "--dataset-seed"),
    (["collect", "beam", "--policy", "itlinq", "--episodes", "1", "--out", "{w}/x.h5"], "itlinq"),
    (["pretrain", "--dataset", "{w}/d.h5", "--out", "{w}/r", "--set", "model.bogus=1"], "model.bogus"),
    (["evaluate", "--run", "{w}/run", "--eval-seed", "-1"], "evaluation.seed"),
    (["evaluate", "--run", "{w}/uncapped", "--set", "model.cap_return_to_go=true"], "no return ceiling"),
    # the sealed test episodes: every way of asking `hodt evaluate` for them
    (["evaluate", "--run", "{w}/run", "--purpose", "test"], "sealed"),
    (["evaluate", "--run", "{w}/run", "--purpose", "test", "--eval-seed", "1"], "sealed"),
    (["evaluate", "--run", "{w}/run", "--purpose", "test", "--set", "evaluation.seed=7"], "sealed"),
    (["evaluate", "--run", "{w}/run", "--purpose", "dataset"], "--purpose"),
    (["rescore", "{w}/folder"], "no results.json"),
    (["rescore", "{w}/file"], "no such report folder"),
    (["reproduce", "power", "--train-seed", "-1", "--out", "{w}/x"], "--train-seed"),
    (["reproduce", "power", "--train-seed", "9223372036854775808", "--out", "{w}/x"], "--train-seed"),
    (["collect", "power", "--policy", "itlinq", "--episodes", "1", "--dataset-seed", "18446744073709551616",
      "--out", "{w}/x.h5"], "--dataset-seed"),
    (["baselines", "power", "--eval-seed", "9223372036854775808", "--out", "{w}/x"], "evaluation.seed"),
    (["pretrain", "--dataset", "{w}/d.h5", "--out", "{w}/r", "--set", "pretrain.seed=2e70"], "pretrain.seed"),
    (["reproduce", "power", "--seed", "0", "--out", "{w}/x"], "--seed"),
    (["reproduce", "radar", "--out", "{w}/x"], "radar"),
    (["reproduce", "power", "--reuse", "{w}/folder", "--out", "{w}/x"], "no stages/ there"),
    (["sweep", "power", "--reuse", "{w}/folder", "--out", "{w}/x"], "no seed_<s>/stages/ there"),
    (["config", "show", "--scenario", "radar"], "radar"),
    (["config", "show", "--set", "nope.x=1"], "unknown config field nope;"),
    (["config", "show", "--preset", "huge"], "huge"),
    (["nosuchcommand"], "nosuchcommand"),
]


def _tree(root: Path) -> dict[str, float]:
    return {str(path): path.stat().st_mtime for path in root.rglob("*")}


def assert_one_error_line(captured, needle: str) -> str:
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("hodt: error: "), lines[0]
    assert "Traceback" not in captured.err
    assert needle in lines[0], lines[0]
    return lines[0]


def _id(case) -> str:
    template = case.values[0] if hasattr(case, "values") else case[0]
    return " ".join(template[:3])


@pytest.mark.parametrize("template,needle", BAD_INPUTS, ids=[_id(case) for case in BAD_INPUTS])
def test_bad_input_is_one_line_and_writes_nothing(world, template, needle, capsys):
    before = _tree(world)
    code = main(_fill(template, world))
    captured = capsys.readouterr()
    assert code == 2, captured.err
    assert_one_error_line(captured, needle)
    assert captured.out == ""
    assert _tree(world) == before  # nothing created, nothing touched
    assert not list(world.rglob("*.tmp*"))


def test_the_table_is_long_enough():
    assert len(BAD_INPUTS) >= 40


def test_sweep_without_the_ray_client(world, capsys, monkeypatch):
    import hodt.reproduce.sweep as sweep_module

    monkeypatch.setattr(sweep_module, "_client_missing", lambda address: True)
    monkeypatch.setattr("ray.is_initialized", lambda: False)
    code = main(["sweep", "power", "--address", "ray://head:10001", "--out", str(world / "sweep")])
    assert code == 2
    assert_one_error_line(capsys.readouterr(), "uv sync --extra cluster")


def test_ctrl_c_names_the_command_that_continues(world, tmp_path, capsys, monkeypatch):
    import hodt.train.pretrain as pretrain_module

    run = tmp_path / "run"

    def interrupted(config, dataset, out, device, resume=False, **options):
        out.mkdir()
        (out / "checkpoint.pt").write_bytes(b"")
        raise KeyboardInterrupt

    monkeypatch.setattr(pretrain_module, "pretrain", interrupted)
    argv = ["pretrain", "--dataset", str(world / "d.h5"), "--out", str(run)]
    assert main(argv) == 130
    lines = capsys.readouterr().err.splitlines()
    assert lines == [f"hodt: interrupted; resume with hodt {' '.join(argv)} --resume"]


def test_ctrl_c_before_the_first_checkpoint_reruns_the_same_command(world, tmp_path, capsys, monkeypatch):
    import hodt.data.dataset as dataset_module

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(dataset_module, "collect", interrupted)
    argv = ["collect", "power", "--policy", "itlinq", "--episodes", "1", "--out", str(tmp_path / "d.h5")]
    assert main(argv) == 130
    last = capsys.readouterr().err.splitlines()[-1]  # after the progress bar's last state
    assert last == f"hodt: interrupted; run again with hodt {' '.join(argv)}"
    assert not list(tmp_path.iterdir())


def test_finetune_from_moves_the_condition_fields_only(world, tmp_path, capsys, monkeypatch):
    import hodt.train.finetune as finetune_module

    called = {}

    def stop(*args, **kwargs):
        called.update(kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(finetune_module, "finetune", stop)
    code = main(["finetune", "--from", str(world / "run"), "--out", str(tmp_path / "ft"),
                 "--set", "power.rings=2", "--set", "finetune.iterations=2",
                 "--set", "model.d_model=16", "--set", "power.traffic.slots=24"])  # the run's own values
    assert code == 130, capsys.readouterr().err
    assert called["moved"] == {"power.rings": "2"}  # the network size moves; the model stays


def test_scoring_accepts_a_fixed_field_at_the_trained_value(world, tmp_path, capsys):
    out = tmp_path / "same"
    assert main(["evaluate", "--run", str(world / "run"), "--out", str(out), "--set", "model.d_model=16",
                 "--set", "pretrain.epochs=1"]) == 0
    capsys.readouterr()


def test_scoring_takes_the_settings_it_accepts(world, tmp_path, capsys):
    """A shorter episode and another load are accepted by a trained policy and change its score."""
    scores = {}
    for name, sets in (("as_trained", []), ("shorter", ["power.traffic.slots=12"]),
                       ("loaded", ["power.traffic.arrival_rate_pps=60"])):
        out = tmp_path / name
        argv = ["evaluate", "--run", str(world / "run"), "--out", str(out)]
        assert main([*argv, *[word for pair in sets for word in ("--set", pair)]]) == 0
        scores[name] = json.loads((out / "evaluation.json").read_text())["methods"]
    capsys.readouterr()
    assert scores["shorter"] != scores["as_trained"] and scores["loaded"] != scores["as_trained"]


# --- a full disk, in a process of its own -------------------------------------------------------------

# Runs ``hodt.cli.main(argv)``; the file-size limit (SIGXFSZ ignored, so writes fail with EFBIG) is set
# at once, or, with ``--after N``, just before the (N+1)-th write of a checkpoint.pt: the disk fills up
# in the middle of a run.
HARNESS = """
import resource, signal, sys
from pathlib import Path
import hodt.checkpoint as checkpoint
from hodt import checkpoint
from hodt.cli import main

signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
argv = sys.argv[1:]
limit, after = 4096, None
if argv[0] == "--after":
    after, argv = int(argv[1]), argv[2:]
if after is None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
else:
    save, writes = checkpoint.save, []

    def full_after(state, path):
        if Path(path).name == "checkpoint.pt":
            writes.append(path)
            if len(writes) > after:
                resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
        save(state, path)

    checkpoint.save = full_after
sys.exit(main(argv))
"""


def _run(args: list[str], *prefix: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", HARNESS, *prefix, *args], capture_output=True, text=True,
                          timeout=300, env=env)


def _assert_disk_full(result: subprocess.CompletedProcess, folder: Path) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.splitlines()  # progress lines, then the error
    assert [line for line in lines if line.startswith("hodt: error")] == lines[-1:], result.stderr
    assert lines[-1].startswith("hodt: error: ") and "File too large" in lines[-1]
    assert "Traceback" not in result.stderr and "Exception" not in result.stderr
    assert not list(folder.rglob("*.tmp*"))


@pytest.mark.slow
def test_full_disk_during_collect(tmp_path):
    out = tmp_path / "d.h5"
    result = _run(["collect", "power", "--policy", "itlinq", "--episodes", "2", "--out", str(out), *COLLECT])
    _assert_disk_full(result, tmp_path)
    assert "free disk space" in result.stderr
    assert not out.exists()


def _weights(run: Path) -> dict:
    return torch.load(run / "model.pt", map_location="cpu", weights_only=True)["state_dict"]


@pytest.mark.slow
def test_full_disk_during_pretrain_then_resume(world, tmp_path, tiny_config):
    args = ["pretrain", "--dataset", str(world / "d.h5"), *tiny_config.sets(**{"pretrain.epochs": 3})]
    assert _run([*args, "--out", str(tmp_path / "whole")], "--after", "99").returncode == 0
    run = tmp_path / "run"
    result = _run([*args, "--out", str(run)], "--after", "1")
    _assert_disk_full(result, run)
    assert "--resume" in result.stderr
    assert torch.load(run / "checkpoint.pt", weights_only=True)["epoch"] == 1  # the last good one
    resumed = _run([*args, "--out", str(run), "--resume"], "--after", "99")
    assert resumed.returncode == 0, resumed.stderr
    for name, tensor in _weights(tmp_path / "whole").items():
        assert torch.equal(tensor, _weights(run)[name]), name


@pytest.mark.slow
def test_full_disk_during_finetune_then_resume(world, tmp_path, tiny_config):
    sets = tiny_config.sets("finetune", **{"finetune.checkpoint_every": 1, "finetune.anchor_episodes": 0})
    args = ["finetune", "--from", str(world / "run"), *sets]
    run = tmp_path / "run"
    result = _run([*args, "--out", str(run)], "--after", "1")
    _assert_disk_full(result, run)
    assert torch.load(run / "checkpoint.pt", weights_only=True)  # the last good one still loads
    resumed = _run([*args, "--out", str(run), "--resume"], "--after", "99")
    assert resumed.returncode == 0, resumed.stderr
    assert (run / "summary.json").is_file()


def test_policy_shape_is_the_shape_training_gives(world):
    from hodt.scenarios import SHAPE_FIELDS, policy_shape

    state = checkpoint.load(world / "run" / "model.pt")
    config = json.loads(state["config"])
    from hodt import config as configuration

    shape = policy_shape(configuration.from_dict(configuration.Config, config), "power")
    assert {name: shape[name] for name in (*SHAPE_FIELDS, "max_slots")} == \
        {name: state["model_config"][name] for name in (*SHAPE_FIELDS, "max_slots")}
