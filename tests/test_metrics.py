"""The metrics log: metrics.jsonl as every reader expects it, and TensorBoard scalars beside it."""

from __future__ import annotations

import builtins
import json

import pytest

from hodt.errors import UserError
from hodt.metrics import MetricsLog, scalars

ROWS = [
    {"iteration": 1, "eval_return": -3.5, "ce": None, "actor_frozen": True, "validation_returns": [-1.0]},
    {"iteration": 2, "eval_return": -2.25, "ce": 0.75, "actor_frozen": False, "validation_returns": [-0.5]},
]


def test_rows_are_appended_as_json_lines(tmp_path):
    (tmp_path / "metrics.jsonl").write_text(json.dumps({"iteration": 0}) + "\n")  # a resumed run's rows
    with MetricsLog(tmp_path) as log:
        for row in ROWS:
            log.append(row)
    text = (tmp_path / "metrics.jsonl").read_text()
    assert text == "".join(json.dumps(row) + "\n" for row in [{"iteration": 0}, *ROWS])
    assert not (tmp_path / "tensorboard").exists()


def test_only_numbers_are_scalars():
    assert scalars(ROWS[1]) == {"iteration": 2.0, "eval_return": -2.25, "ce": 0.75}


def test_a_missing_tensorboard_is_a_user_error(tmp_path, monkeypatch):
    real_import = builtins.__import__

    def without_tensorboard(name, *args, **kwargs):
        if name.startswith("torch.utils.tensorboard") or name.startswith("tensorboard"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", without_tensorboard)
    with pytest.raises(UserError, match="uv sync --extra tensorboard"):
        MetricsLog(tmp_path, tensorboard=True)


@pytest.mark.parametrize("step_key", ["iteration", "epoch"])
def test_tensorboard_gets_every_numeric_field_at_the_rows_step(tmp_path, step_key):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    rows = [{step_key: row["iteration"], **{k: v for k, v in row.items() if k != "iteration"}}
            for row in ROWS]
    with MetricsLog(tmp_path, tensorboard=True) as log:
        for row in rows:
            log.append(row)
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    assert sorted(events.Tags()["scalars"]) == sorted(["ce", "eval_return", step_key])
    assert [(e.step, e.value) for e in events.Scalars("eval_return")] == [(1, -3.5), (2, -2.25)]
    assert [(e.step, e.value) for e in events.Scalars("ce")] == [(2, 0.75)]  # None is not logged
    assert (tmp_path / "metrics.jsonl").read_text().count("\n") == 2
