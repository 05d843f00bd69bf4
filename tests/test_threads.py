"""A training run computes with its config's thread count (``pretrain.threads``,
``finetune.threads``) however it is started, so one stage key is one computation; a resume on
another count is refused unless ``--allow-thread-change``."""

from __future__ import annotations

import json

import pytest
import torch

import hodt.reproduce.pipeline as pipeline
from hodt import config as configuration
from hodt.cli import main
from hodt.errors import UserError
from hodt.reproduce.pipeline import plan, reproduce, teacher_config

# the shared tiny config, a few episodes per dataset, short baselines, no held-out or test scoring
REPRODUCE = {
    "reproduce.dataset_episodes": 2,
    "baselines.wmmse_max_iters": 10,
    "baselines.descent_max_sweeps": 3,
    "reproduce.held_out_episodes": 0,
    "reproduce.test_episodes": 0,
}


@pytest.fixture(scope="module")
def tiny(tiny_config):
    return tiny_config.but(**REPRODUCE)


@pytest.fixture
def two_threads():
    """A process default of 2 threads (the conftest's is 1), so that one thread is not true by default."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def chains_run(tmp_path_factory, tiny):
    """The default reproduction: both chains, each in its own process (``hodt.reproduce.chains``)."""
    out = tmp_path_factory.mktemp("threads") / "both"
    reproduce("power", tiny(), 0, out, "cpu", preset="tiny", show_progress=False, parallel=True)
    return out


def _stage(out, name: str):
    (folder,) = (out / "stages").glob(f"{name}-*")
    return folder


def _weights(out, name: str = "finetune-medium") -> dict:
    return torch.load(_stage(out, name) / "model.pt", weights_only=True)["state_dict"]


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[key], b[key]) for key in a)


@pytest.mark.slow
def test_every_way_to_run_the_medium_chain_gives_the_same_weights(chains_run, tiny, tmp_path, two_threads):
    medium_only = reproduce("power", tiny(**{"reproduce.chains": "medium"}), 0, tmp_path / "chains-medium",
                            "cpu", preset="tiny", show_progress=False)
    assert medium_only["cached_stages"] == [] and torch.get_num_threads() == 2
    reproduce("power", tiny(), 0, tmp_path / "only-medium", "cpu", preset="tiny", show_progress=False,
              only="medium")
    assert torch.get_num_threads() == 2  # the run's count is restored after it
    for out in (tmp_path / "chains-medium", tmp_path / "only-medium"):
        for name in ("pretrain-medium", "finetune-medium"):
            assert _stage(out, name).name == _stage(chains_run, name).name  # one key
            assert _same(_weights(out, name), _weights(chains_run, name)), (out.name, name)
        recorded = json.loads((_stage(out, "finetune-medium") / "config.json").read_text())
        assert recorded["torch_threads"] == 1


def test_a_thread_count_other_than_one_enters_the_stage_keys(tiny, tmp_path):
    config = tiny()
    assert "threads" not in configuration.key_dict(config.pretrain)  # the keys of one-thread runs stand
    assert "threads" not in configuration.key_dict(config.finetune)
    keys = {name: stage.key for name, stage in plan(config, "power", 0, tmp_path).items()}
    two = {name: stage.key for name, stage in
           plan(tiny(**{"pretrain.threads": 2}), "power", 0, tmp_path).items()}
    changed = {name for name in keys if keys[name] != two[name]}
    assert {"pretrain-medium", "finetune-medium", "pretrain-expert", "finetune-expert"} <= changed
    assert not {"baselines", "collect-medium", "collect-expert"} & changed
    two = {name: stage.key for name, stage in
           plan(tiny(**{"finetune.threads": 2}), "power", 0, tmp_path).items()}
    assert {name for name in keys if keys[name] != two[name]} >= {"finetune-medium", "finetune-expert"}
    assert two["pretrain-medium"] == keys["pretrain-medium"]


@pytest.mark.slow
def test_a_pretraining_resumed_on_another_thread_count_is_refused_but_with_the_flag(chains_run, tiny,
                                                                                    tmp_path, capsys):
    dataset = _stage(chains_run, "collect-medium") / "dataset.h5"
    run = tmp_path / "run"
    sets = tiny.sets("power", "model", "pretrain")
    assert main(["pretrain", "--dataset", str(dataset), "--out", str(run), *sets]) == 0
    assert json.loads((run / "config.json").read_text())["torch_threads"] == 1
    capsys.readouterr()
    resumed = ["pretrain", "--dataset", str(dataset), "--out", str(run), "--resume", *sets,
               "--set", "pretrain.threads=2"]
    assert main(resumed) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert ("the run computed with 1 threads; resuming with 2 gives other weights than an uninterrupted "
            "run: pass --allow-thread-change to resume anyway") in err
    assert main([*resumed, "--allow-thread-change"]) == 0
    assert "ran with 1 torch thread(s), this run has 2" in capsys.readouterr().err


@pytest.mark.slow
def test_a_reproduction_resumes_a_stage_of_another_thread_count_only_with_the_flag(tiny, tmp_path):
    reproduce("power", tiny(), 0, tmp_path, "cpu", preset="tiny", show_progress=False, only="medium")
    folder = _stage(tmp_path, "finetune-medium")
    (folder / "stage.json").unlink()  # as if killed after its last checkpoint
    recorded = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**recorded, "torch_threads": 2}))  # run on 2 threads
    with pytest.raises(UserError, match="the run computed with 2 threads; resuming with 1 gives other"):
        reproduce("power", tiny(), 0, tmp_path, "cpu", preset="tiny", show_progress=False, only="medium")
    resumed = reproduce("power", tiny(), 0, tmp_path, "cpu", preset="tiny", show_progress=False,
                        only="medium", allow_thread_change=True)
    assert resumed["resumed_stages"] == ["finetune-medium"]


def test_the_cli_passes_the_flag_to_a_reproduction(monkeypatch, tmp_path, tiny):
    seen = {}

    def fake(*args, **kwargs):
        seen.update(kwargs)
        return {"wall_seconds": {}}

    monkeypatch.setattr(pipeline, "reproduce", fake)
    args = ["reproduce", "power", "--only", "medium", "--out", str(tmp_path / "out")]
    assert main([*args, "--allow-thread-change"]) == 0 and seen["allow_thread_change"] is True
    assert main(args) == 0 and seen["allow_thread_change"] is False


def test_the_datasets_polish_enters_the_collect_keys_and_the_teacher_alone(tiny, tmp_path):
    plain = plan(tiny(), "power", 0, tmp_path)
    polished = plan(tiny(**{"reproduce.dataset_polish_sweeps": 3}), "power", 0, tmp_path)
    changed = {name for name in plain if plain[name].key != polished[name].key}
    assert {"collect-medium", "collect-expert"} <= changed and "baselines" not in changed
    assert teacher_config(tiny(), plain["collect-medium"].inputs) == tiny()
    teacher = teacher_config(tiny(), polished["collect-medium"].inputs)
    assert teacher.baselines.wmmse_polish_sweeps == 3
    assert polished["baselines"].inputs["baselines"].get("wmmse_polish_sweeps", 0) == 0  # the scored WMMSE
